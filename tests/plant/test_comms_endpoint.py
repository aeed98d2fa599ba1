"""Threaded endpoints over real loopback UDP sockets (plant/comms.py: Endpoint).

Two endpoints in one process on ephemeral ports: round trip, latest-packet-wins with the
fault-injecting transport (0/10/30/50 % loss with reordering and duplication) while a reader
thread polls ``latest()`` like a control loop, peer-loss detection after the sender stops, a
restarted sender rejoining, authentication on by default, allow-list, publish timeout and clean
shutdown. No wall-clock timing is asserted; waits are bounded so a failure cannot hang.
"""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest

from teleonudge.models.config import ParameterError
from teleonudge.plant import comms
from teleonudge.plant.comms import (
    AuthSettings,
    DeviceState,
    DeviceType,
    Endpoint,
    EndpointConfig,
    FaultConfig,
    FaultyTransport,
    LinkSettings,
    Message,
    PeerSpec,
    SchemaError,
    UdpTransport,
)

KEY = b"\x11" * 32


def haptic_msg(k: int) -> Message:
    """The k-th sample of a handle moving along x; timestamp k [s] identifies the sample."""
    return Message(
        "haptic_state",
        DeviceType.haptic,
        DeviceState.engaged,
        float(k),
        dict(
            handle_position=(1e-4 * (k % 10_000), 0.0, 0.0),
            handle_orientation=(1.0, 0.0, 0.0, 0.0),
            handle_twist=(0.0,) * 6,
            rendered_wrench=(0.0,) * 6,
            gripper_command=0.0,
            clutch=False,
        ),
    )


def avatar_msg(k: int) -> Message:
    return Message(
        "avatar_state",
        DeviceType.avatar,
        DeviceState.engaged,
        float(k),
        dict(
            ee_position=(0.4, 0.0, 0.3),
            ee_orientation=(0.0, 1.0, 0.0, 0.0),
            ee_twist=(0.0,) * 6,
            contact_wrench=(0.0, 0.0, -2.5, 0.0, 0.0, 0.0),
            gripper_width=0.08,
            grasped=False,
            head_pan_tilt=(0.1, -0.2),
        ),
    )


@contextlib.contextmanager
def endpoints(
    *,
    auth_a: bool = True,
    auth_b: bool = True,
    key_a: bytes | None = KEY,
    key_b: bytes | None = KEY,
    link: LinkSettings | None = None,
    faults: FaultConfig | None = None,
    seed: int = 0,
    port_a: int = 0,
):
    """haptic endpoint ``a`` and avatar endpoint ``b`` linked on loopback; ``a``'s outgoing
    datagrams pass through a FaultyTransport if ``faults``."""
    link = link or LinkSettings()
    ta = UdpTransport("127.0.0.1", port_a)
    tb = UdpTransport("127.0.0.1", 0)
    made: list[Endpoint] = []
    try:
        cfg_a = EndpointConfig(
            "haptic", "haptic", (PeerSpec("avatar", "avatar", *tb.address),), link=link, auth=AuthSettings(enabled=auth_a)
        )
        cfg_b = EndpointConfig(
            "avatar", "avatar", (PeerSpec("haptic", "haptic", *ta.address),), link=link, auth=AuthSettings(enabled=auth_b)
        )
        transport_a = FaultyTransport(ta, faults, np.random.default_rng(seed)) if faults else ta
        a = Endpoint(cfg_a, key=key_a if auth_a else None, transport=transport_a)
        made.append(a)
        b = Endpoint(cfg_b, key=key_b if auth_b else None, transport=tb)
        made.append(b)
        yield a, b
    finally:
        for e in made:
            e.close()
        ta.close()
        tb.close()


def wait_until(pred, timeout: float = 3.0, step: float = 0.002) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


def test_round_trip_over_loopback_udp():
    with endpoints() as (a, b):
        sent_a = a.publish(haptic_msg(7))
        sent_b = b.publish(avatar_msg(3))
        ra = b.wait_for("haptic", "haptic_state", timeout=3.0)
        rb = a.wait_for("avatar", "avatar_state", timeout=3.0)
        assert ra is not None and rb is not None
        assert ra.message == sent_a and rb.message == sent_b  # exact (float64 on the wire)
        assert ra.sender == "haptic" and ra.session == a.session and ra.source == a.address
        assert wait_until(lambda: b.peer_status("haptic").accepted >= 20)
        assert b.peer_alive("haptic") and a.peer_alive("avatar")
        assert b.connected() == {"haptic": True} and a.connected() == {"avatar": True}
        status = b.peer_status("haptic")
        assert status.rate_hz > 0 and status.heard
        for c in (a.counters(), b.counters()):
            assert c["rejected"] == 0 and c["internal_errors"] == 0 and c["send_errors"] == 0


@pytest.mark.parametrize("loss", [0.0, 0.1, 0.3, 0.5])
def test_latest_never_returns_stale_or_out_of_order_under_faults(loss):
    """A publisher thread updates the handle sample at ~1 kHz; the haptic endpoint sends at
    800 Hz through loss, 20 % reordering (held 4 ms, ~3 periods) and 10 % duplication; a reader
    thread polls latest() as a control loop would. Whatever arrives, the reader never sees the
    sequence number or the sample timestamp go backwards."""
    faults = FaultConfig(loss=loss, reorder=0.2, reorder_delay_s=0.004, duplicate=0.1, jitter_s=0.001)
    with endpoints(faults=faults, seed=int(loss * 10)) as (a, b):
        stop = threading.Event()
        seen: list[tuple[int, float]] = []

        def publisher():
            k = 0
            while not stop.is_set():
                a.publish(haptic_msg(k))
                k += 1
                time.sleep(0.001)

        def reader():
            while not stop.is_set():
                r = b.latest("haptic", "haptic_state")
                if r is not None and (not seen or seen[-1][0] != r.seq):
                    seen.append((r.seq, r.message.timestamp))
                time.sleep(0.0003)

        threads = [threading.Thread(target=publisher), threading.Thread(target=reader)]
        for t in threads:
            t.start()
        # run until ~300 frames have been submitted to the faulty transport (or 5 s)
        inj = a._transport.injector  # type: ignore[attr-defined]
        wait_until(lambda: inj.submitted >= 300, timeout=5.0)
        stop.set()
        for t in threads:
            t.join(5.0)
        time.sleep(0.02)  # let held-back datagrams arrive
        counters = b.counters()
        status = b.peer_status("haptic")
    assert len(seen) > 10
    seqs = [s for s, _ in seen]
    stamps = [t for _, t in seen]
    assert all(y > x for x, y in zip(seqs, seqs[1:]))
    assert all(y >= x for x, y in zip(stamps, stamps[1:]))
    assert counters["accepted"] > 0
    # the faults happened and were refused, by the right counters
    assert counters["replay"] > 0  # duplicates
    assert counters["out_of_order"] > 0  # held-back frames
    assert counters["rejected"] == counters["replay"] + counters["out_of_order"]
    # the loss estimate agrees with what the injector dropped (edge effects: frames in flight)
    injected = inj.dropped / inj.submitted
    assert abs(status.loss_fraction - injected) < 0.05


def test_peer_loss_detected_after_the_sender_stops():
    link = LinkSettings(watchdog_s=0.05)
    with endpoints(link=link) as (a, b):
        a.publish(haptic_msg(0))
        assert b.wait_for("haptic", "haptic_state", timeout=3.0) is not None
        assert b.peer_alive("haptic")
        a.close()
        t_closed = b.now()
        assert wait_until(lambda: not b.peer_alive("haptic"), timeout=3.0)
        s = b.peer_status("haptic")
        assert s.last_seen is not None and s.last_seen <= t_closed
        # the watchdog fires exactly watchdog_s after the last accepted frame
        assert b.peer_alive("haptic", now=s.last_seen + 0.05 - 1e-9)
        assert not b.peer_alive("haptic", now=s.last_seen + 0.05 + 1e-9)
        assert not s.alive and s.silence_s is not None and s.silence_s > 0.05
        assert b.connected() == {"haptic": False}


def test_restarted_sender_rejoins():
    with endpoints() as (a, b):
        a.publish(haptic_msg(1))
        first = b.wait_for("haptic", "haptic_state", timeout=3.0)
        assert first is not None
        port = a.address[1]
        a.close()
        cfg = a.config
        # a new process on the same address: a new (larger) session, sequence numbers from 1
        a2 = Endpoint(cfg, key=KEY, transport=UdpTransport("127.0.0.1", port))
        try:
            assert a2.session > a.session
            a2.publish(haptic_msg(100))
            r = b.wait_for("haptic", "haptic_state", timeout=3.0, after_seq=0)
            assert wait_until(lambda: (x := b.latest("haptic", "haptic_state")) is not None and x.session == a2.session)
            r = b.latest("haptic", "haptic_state")
            assert r.message.timestamp == 100.0
            assert b.peer_status("haptic").restarts == 1
        finally:
            a2.close()


def test_unauthenticated_sender_is_rejected_unless_auth_is_explicitly_disabled():
    # sender without authentication, receiver with the default (on)
    with endpoints(auth_a=False) as (a, b):
        a.publish(haptic_msg(0))
        assert b.wait_for("haptic", "haptic_state", timeout=0.3) is None
        assert b.counters()["unauthenticated"] > 0 and b.counters()["accepted"] == 0
    # sender with the wrong key
    with endpoints(key_a=b"\x22" * 32) as (a, b):
        a.publish(haptic_msg(0))
        assert b.wait_for("haptic", "haptic_state", timeout=0.3) is None
        assert b.counters()["bad_mac"] > 0 and b.counters()["accepted"] == 0
    # both explicitly unauthenticated: accepted
    with endpoints(auth_a=False, auth_b=False) as (a, b):
        a.publish(haptic_msg(0))
        assert b.wait_for("haptic", "haptic_state", timeout=3.0) is not None


def test_datagrams_from_outside_the_allow_list_are_counted_not_applied():
    with endpoints() as (a, b):
        a.publish(haptic_msg(0))
        assert b.wait_for("haptic", "haptic_state", timeout=3.0) is not None
        before = b.latest("haptic", "haptic_state")
        # a correctly signed, newer frame claiming to be "haptic", but from another socket
        rogue = UdpTransport("127.0.0.1", 0)
        try:
            f = comms.Frame("haptic", a.session, 10**12, time.time(), comms.validate_message(haptic_msg(999)))
            for _ in range(5):
                rogue.send(comms.encode(f, KEY), b.address)
            rogue.send(b"\x00" * 10, b.address)
            assert wait_until(lambda: b.counters()["unknown_peer"] >= 5 and b.counters()["malformed"] >= 1)
        finally:
            rogue.close()
        r = b.latest("haptic", "haptic_state")
        assert r.message.timestamp != 999.0 and r.seq < 10**12
        assert r.seq >= before.seq


def test_hung_publisher_falls_silent_after_publish_timeout():
    link = LinkSettings(publish_timeout_s=0.05, watchdog_s=0.05)
    with endpoints(link=link) as (a, b):
        a.publish(haptic_msg(0))  # and never again
        assert b.wait_for("haptic", "haptic_state", timeout=3.0) is not None
        assert wait_until(lambda: a.counters()["suppressed_stale"] > 0)
        sent = a.counters()["sent"]
        time.sleep(0.1)
        assert a.counters()["sent"] == sent
        assert wait_until(lambda: not b.peer_alive("haptic"))
        a.publish(haptic_msg(1))  # publishing again resumes the stream
        assert wait_until(lambda: b.peer_alive("haptic"))


def test_publish_validates_and_targets():
    with endpoints() as (a, b):
        with pytest.raises(SchemaError, match="endpoint haptic is a haptic; message says avatar"):
            a.publish(avatar_msg(0))
        bad = haptic_msg(0)
        bad = Message(bad.msg_type, bad.device_type, bad.device_state, 0.0, {**bad.payload, "gripper_command": float("nan")})
        with pytest.raises(SchemaError, match="gripper_command: must be finite"):
            a.publish(bad)
        with pytest.raises(ParameterError, match=r"\['central'\] are not peers of haptic"):
            a.publish(haptic_msg(0), to=["central"])
        a.publish(haptic_msg(0), to=["avatar"])
        assert b.wait_for("haptic", "haptic_state", timeout=3.0) is not None
        a.unpublish("haptic_state")
        with pytest.raises(KeyError, match="not an allow-listed peer"):
            b.latest("central", "central_state")


def test_close_is_idempotent_and_joins_threads():
    with endpoints() as (a, b):
        names = {f"comms-send-{a.name}", f"comms-recv-{a.name}"}
        assert names <= {t.name for t in threading.enumerate()}
        a.close()
        a.close()
        assert a.closed
        assert not names & {t.name for t in threading.enumerate() if t.is_alive()}
        with pytest.raises(RuntimeError, match="closed"):
            a.start()
        assert a.wait_for("avatar", "avatar_state", timeout=0.01) is None


def test_each_destination_sees_gapless_sequence_numbers():
    """A sender with two peers and different message types for each (haptic_state to one,
    device_status to the other) numbers its frames per destination: on a lossless link each
    receiver counts zero loss. (With one shared counter each receiver saw every other number
    and reported ~50 % loss.)"""
    ta, tb, tc = (UdpTransport("127.0.0.1", 0) for _ in range(3))
    made: list[Endpoint] = []
    try:
        cfg_a = EndpointConfig("haptic", "haptic", (PeerSpec("avatar", "avatar", *tb.address), PeerSpec("arm", "arm", *tc.address)))
        cfg_b = EndpointConfig("avatar", "avatar", (PeerSpec("haptic", "haptic", *ta.address),))
        cfg_c = EndpointConfig("arm", "arm", (PeerSpec("haptic", "haptic", *ta.address),))
        a, b, c = (Endpoint(cfg, key=KEY, transport=t) for cfg, t in ((cfg_a, ta), (cfg_b, tb), (cfg_c, tc)))
        made += [a, b, c]
        a.publish(haptic_msg(1), to=["avatar"])
        a.publish(Message("device_status", DeviceType.haptic, DeviceState.engaged, 0.0,
                          dict(faults=frozenset(), connected=frozenset(), at_origin=False, at_home=False, central_seq_seen=0)),
                  to=["arm"])
        assert wait_until(lambda: b.peer_status("haptic").accepted >= 50 and c.peer_status("haptic").accepted >= 50)
        for receiver in (b, c):
            st = receiver.peer_status("haptic")
            assert st.loss_fraction == 0.0 and st.recent_loss_fraction == 0.0, st
        assert b.latest("haptic", "device_status") is None and c.latest("haptic", "haptic_state") is None
    finally:
        for e in made:
            e.close()
        for t in (ta, tb, tc):
            t.close()
