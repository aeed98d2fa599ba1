"""Benchmark of the communication layer (plant/comms.py) on this machine, over loopback.

Ours against the peer "plain MsgPack over UDP" (msgpack.packb/unpackb of the same envelope, no
MAC, no schema validation, no replay/order checks) in the same run:

- codec cost per haptic_state frame: encode (pack + HMAC-SHA256; the send thread's path) and
  decode (HMAC check + unpack + full schema validation + admission);
- synchronous ping-pong round trip over two loopback UDP sockets (no threads): encode, send,
  receive, decode, reply, receive, decode;
- threaded Endpoint: publish() -> available in latest() on the other endpoint, with the send
  thread at 800 Hz (includes waiting for the next send tick, 0..1.25 ms);
- send-thread pacing (fraction of late 800 Hz ticks) and peer-loss detection time after the
  sender closes (watchdog 100 ms, polled every 1 ms).

Usage: python benchmarks/comms.py [--quick]. The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import socket
import sys
import threading
import time

import msgpack
import numpy as np

from teleonudge.plant import comms
from teleonudge.plant.comms import (
    AuthSettings,
    DeviceType,
    Endpoint,
    EndpointConfig,
    Frame,
    LinkSettings,
    Message,
    PeerSpec,
    ReceiverPolicy,
    ReceiverState,
    UdpTransport,
)

KEY = bytes(range(32))


def haptic_message(t: float) -> Message:
    return comms.validate_message(
        Message(
            "haptic_state",
            DeviceType.haptic,
            "engaged",
            t,
            dict(
                handle_position=(0.1, -0.05, 0.2),
                handle_orientation=(1.0, 0.0, 0.0, 0.0),
                handle_twist=(0.01, 0.0, 0.0, 0.0, 0.0, 0.0),
                rendered_wrench=(0.0, 0.0, 1.5, 0.0, 0.0, 0.0),
                gripper_command=0.0,
                clutch=False,
            ),
        )
    )


def per_call_us(fn, n: int, repeats: int = 5) -> float:
    """Best of ``repeats`` mean per-call CPU-time [us] (this machine is shared: CPU time is the
    stable figure)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time() - t0) / n)
    return best * 1e6


def codec(n: int) -> dict[str, float]:
    msg = haptic_message(1.0)
    policy = ReceiverPolicy(peers={"haptic": PeerSpec("haptic", "haptic", "127.0.0.1", 47102)}, schemas=comms.DEFAULT_SCHEMAS)
    seq = [0]

    def ours_encode():
        seq[0] += 1
        return comms.encode(Frame("haptic", 5, seq[0], 1.8e9, msg), KEY, validate=False)

    datagrams = [comms.encode(Frame("haptic", 5, k + 1, 1.8e9, msg), KEY) for k in range(n * 6)]
    state = ReceiverState(policy)
    it = iter(datagrams)

    def ours_decode():
        return comms.decode(next(it), KEY, state, 0.0, wall=1.8e9)

    env = ["haptic_state", 1, "haptic", 5, 1, 1.8e9, "haptic", "engaged", 1.0, dict(msg.payload)]
    packed = msgpack.packb(env)
    out = {
        "encode_us": per_call_us(ours_encode, n),
        "decode_us": per_call_us(ours_decode, n),
        "peer_encode_us": per_call_us(lambda: msgpack.packb(env), n),
        "peer_decode_us": per_call_us(lambda: msgpack.unpackb(packed), n),
        "frame_bytes": float(len(datagrams[0])),
        "peer_frame_bytes": float(len(packed)),
    }
    if state.rejections and sum(state.rejections.values()):
        raise RuntimeError(f"benchmark decodes were rejected: {state.counters()}")
    return out


def ping_pong(n: int, chunk: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Round-trip times [us] of n synchronous ping-pongs between two loopback sockets, ours and
    the peer's, interleaved in chunks so both see the same load on this shared machine."""
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))
    a.settimeout(1.0)
    b.settimeout(1.0)
    pa, pb = a.getsockname(), b.getsockname()
    peers = {
        "haptic": PeerSpec("haptic", "haptic", *pa),
        "avatar": PeerSpec("avatar", "avatar", *pb),
    }
    pol = ReceiverPolicy(peers=peers, schemas=comms.DEFAULT_SCHEMAS)
    st_a, st_b = ReceiverState(pol), ReceiverState(pol)
    msg = haptic_message(1.0)
    reply_msg = comms.validate_message(
        Message(
            "avatar_state", "avatar", "engaged", 1.0,
            dict(ee_position=(0.4, 0.0, 0.3), ee_orientation=(0.0, 1.0, 0.0, 0.0), ee_twist=(0.0,) * 6,
                 contact_wrench=(0.0,) * 6, gripper_width=0.08, grasped=False, head_pan_tilt=(0.0, 0.0)),
        )
    )
    env = ["haptic_state", 1, "haptic", 5, 1, 1.8e9, "haptic", "engaged", 1.0, dict(msg.payload)]
    renv = ["avatar_state", 1, "avatar", 5, 1, 1.8e9, "avatar", "engaged", 1.0, dict(reply_msg.payload)]
    ours_rtt: list[float] = []
    peer_rtt: list[float] = []
    k = 0
    try:
        while len(ours_rtt) < n:
            for _ in range(chunk):
                k += 1
                t0 = time.perf_counter()
                a.sendto(comms.encode(Frame("haptic", 5, k, time.time(), msg), KEY, validate=False), pb)
                data, src = b.recvfrom(65536)
                got = comms.decode(data, KEY, st_b, time.monotonic(), wall=time.time(), source=src)
                if not isinstance(got, comms.Received):
                    raise RuntimeError(f"ping rejected: {got}")
                b.sendto(comms.encode(Frame("avatar", 5, k, time.time(), reply_msg), KEY, validate=False), pa)
                data, src = a.recvfrom(65536)
                got = comms.decode(data, KEY, st_a, time.monotonic(), wall=time.time(), source=src)
                if not isinstance(got, comms.Received):
                    raise RuntimeError(f"pong rejected: {got}")
                ours_rtt.append((time.perf_counter() - t0) * 1e6)
            for _ in range(chunk):
                t0 = time.perf_counter()
                env[4] = k
                a.sendto(msgpack.packb(env), pb)
                data, _ = b.recvfrom(65536)
                msgpack.unpackb(data)
                renv[4] = k
                b.sendto(msgpack.packb(renv), pa)
                data, _ = a.recvfrom(65536)
                msgpack.unpackb(data)
                peer_rtt.append((time.perf_counter() - t0) * 1e6)
    finally:
        a.close()
        b.close()
    return np.array(ours_rtt[:n]), np.array(peer_rtt[:n])


def endpoint_latency(duration_s: float) -> dict[str, float]:
    """publish -> latest() latency [us] and send-thread pacing with two threaded endpoints."""
    ta, tb = UdpTransport(), UdpTransport()
    link = LinkSettings(send_rate_hz=800.0, watchdog_s=0.1)
    cfg_a = EndpointConfig("haptic", "haptic", (PeerSpec("avatar", "avatar", *tb.address),), link=link, auth=AuthSettings())
    cfg_b = EndpointConfig("avatar", "avatar", (PeerSpec("haptic", "haptic", *ta.address),), link=link, auth=AuthSettings())
    a = Endpoint(cfg_a, key=KEY, transport=ta)
    b = Endpoint(cfg_b, key=KEY, transport=tb)
    first_seen: dict[float, float] = {}
    stop = threading.Event()

    def reader():
        last = None
        while not stop.is_set():
            r = b.latest("haptic", "haptic_state")
            if r is not None and r is not last:
                last = r
                # the publish time rides in the message timestamp (same process, same clock)
                first_seen.setdefault(r.message.timestamp, r.received_at)
            time.sleep(0.0002)

    th = threading.Thread(target=reader)
    th.start()
    try:
        t_end = time.monotonic() + duration_s
        base = haptic_message(0.0)
        while time.monotonic() < t_end:
            a.publish(dataclasses.replace(base, timestamp=time.monotonic()))
            time.sleep(0.001)
        stop.set()
        th.join()
        lat = np.array([seen - t for t, seen in first_seen.items()]) * 1e6
        counters_a = a.counters()
        counters_b = b.counters()
        # peer-loss detection: close the sender, poll the watchdog every 1 ms
        t_close = b.now()
        a.close()
        t_flip = None
        while b.now() - t_close < 2.0:
            if not b.peer_alive("haptic"):
                t_flip = b.now()
                break
            time.sleep(0.001)
        last_seen = b.peer_status("haptic").last_seen
    finally:
        stop.set()
        a.close()
        b.close()
    return {
        "latency_p50_us": float(np.percentile(lat, 50)),
        "latency_p99_us": float(np.percentile(lat, 99)),
        "late_tick_fraction": counters_a["late_ticks"] / max(1, counters_a["ticks"]),
        "send_rate_hz": counters_a["ticks"] / duration_s,
        "rejected": float(counters_b["rejected"]),
        "loss_detect_ms": float("nan") if t_flip is None else (t_flip - t_close) * 1e3,
        "loss_detect_after_last_frame_ms": float("nan") if t_flip is None or last_seen is None else (t_flip - last_seen) * 1e3,
        "samples": float(len(lat)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smaller run for smoke tests")
    args = parser.parse_args(argv)
    n_codec = 500 if args.quick else 5000
    n_pp = 300 if args.quick else 5000
    duration = 1.0 if args.quick else 10.0

    figures: dict[str, float] = {}
    figures.update(codec(n_codec))
    print(f"codec: encode {figures['encode_us']:.1f} us (peer {figures['peer_encode_us']:.1f}), "
          f"decode {figures['decode_us']:.1f} us (peer {figures['peer_decode_us']:.1f}), "
          f"{figures['frame_bytes']:.0f} B (peer {figures['peer_frame_bytes']:.0f} B)")
    ours, peer = ping_pong(n_pp)
    figures.update(
        rtt_p50_us=float(np.percentile(ours, 50)),
        rtt_p99_us=float(np.percentile(ours, 99)),
        peer_rtt_p50_us=float(np.percentile(peer, 50)),
        peer_rtt_p99_us=float(np.percentile(peer, 99)),
    )
    print(f"loopback ping-pong RTT: p50 {figures['rtt_p50_us']:.0f} us, p99 {figures['rtt_p99_us']:.0f} us "
          f"(peer p50 {figures['peer_rtt_p50_us']:.0f}, p99 {figures['peer_rtt_p99_us']:.0f})")
    ep = endpoint_latency(duration)
    figures.update(ep)
    print(f"endpoint publish->latest at 800 Hz: p50 {ep['latency_p50_us']:.0f} us, p99 {ep['latency_p99_us']:.0f} us "
          f"over {ep['samples']:.0f} samples; send rate {ep['send_rate_hz']:.1f} Hz, late ticks "
          f"{100 * ep['late_tick_fraction']:.2f} %; peer loss detected {ep['loss_detect_ms']:.1f} ms after close "
          f"({ep['loss_detect_after_last_frame_ms']:.1f} ms after the last frame; watchdog 100 ms)")
    result = {
        "benchmark": "comms",
        "figures": {k: round(v, 3) for k, v in figures.items()},
        "peer": "plain MsgPack over UDP (msgpack.packb/unpackb, no MAC, no schema, no replay checks)",
        "versions": {
            "python": platform.python_version(),
            "msgpack": ".".join(map(str, msgpack.version)),
            "numpy": np.__version__,
            "cpus": str(len(__import__("os").sched_getaffinity(0))),
        },
        "quick": args.quick,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
