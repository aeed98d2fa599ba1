"""Benchmark of the live plant on this machine: the whole set (central + MuJoCo avatar + virtual
haptic device driven by the follower + operator console, separate OS processes over loopback
UDP) through one engaged trial of ``--duration`` seconds (60 by default).

Figures, measured while engaged:

- ``period_p50_us``, ``period_p99_us``, ``late_fraction``: the avatar's 1 kHz control-loop
  period (MuJoCo step + the impedance step + the shared-state exchange) and the fraction of
  periods over 2 ms;
- ``latency_p50_us``, ``latency_p99_us``: handle-to-robot-command latency — from the haptic
  control thread sampling the handle to the avatar's control tick that applies the command
  mapped from it (haptic control 1 kHz -> data thread 800 Hz -> send thread 800 Hz ->
  MsgPack + HMAC over loopback UDP -> receive, validation, admission -> avatar data thread
  -> shared state -> avatar control 1 kHz; wall clock on one machine).

Peers, in the same run and under the same load: a bare 1 kHz ``time.sleep`` loop thread that
does nothing (the scheduling floor of this machine right now) and raw UDP one-way latency at
800 Hz between two loopback sockets in one process (no MsgPack, no MAC, no threads between
packet and measurement: the network floor). The load average is printed before and after.

Usage: python benchmarks/live.py [--quick] [--duration S] [--realtime]. ``--quick`` runs a
5 s trial. ``--realtime`` runs the live processes with SCHED_RR (``live.process_priority``)
as a lab deployment would; the default is normal scheduling. The last line printed is one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from teleonudge.plant.comms import write_key_file
from teleonudge.plant.live import PeriodicLoop, free_udp_ports, write_topology
from teleonudge.plant.live_cli import launch



class PeerProbes:
    """The same-run peers: a no-op 1 kHz sleep loop and raw loopback UDP one-way latency at 800 Hz."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.loop = PeriodicLoop("peer-1kHz", 1000.0, lambda now, due: None, self.stop)
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.bind(("127.0.0.1", 0))
        self.rx.settimeout(0.05)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.lat: list[float] = []
        self.active = False
        self._threads = [threading.Thread(target=self._send, daemon=True), threading.Thread(target=self._recv, daemon=True)]

    def start(self) -> None:
        self.loop.start()
        for t in self._threads:
            t.start()

    def _send(self) -> None:
        addr = self.rx.getsockname()
        period = 1.0 / 800.0
        nxt = time.perf_counter()
        while not self.stop.is_set():
            self.tx.sendto(struct.pack("<d", time.perf_counter()), addr)
            nxt += period
            d = nxt - time.perf_counter()
            if d > 0:
                time.sleep(d)

    def _recv(self) -> None:
        while not self.stop.is_set():
            try:
                data, _ = self.rx.recvfrom(64)
            except TimeoutError:
                continue
            t = time.perf_counter()
            if self.active:
                self.lat.append(t - struct.unpack("<d", data)[0])

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(1.0)
        self.loop.join(1.0)
        self.rx.close()
        self.tx.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a 5 s trial")
    ap.add_argument("--duration", type=float, default=None, help="engaged trial length [s] (default 60)")
    ap.add_argument("--realtime", action="store_true", help="SCHED_RR for the live processes (live.process_priority = 10)")
    ap.add_argument("--keep", action="store_true", help="keep the run directory")
    args = ap.parse_args()
    duration = args.duration if args.duration is not None else (5.0 if args.quick else 60.0)
    work = Path(tempfile.mkdtemp(prefix="teleonudge_live_bench_"))
    key = write_key_file(work / "comms.key")
    topo = write_topology(work / "comms.toml", dict(zip(["central", "operator", "haptic", "avatar"], free_udp_ports(4))), key)
    prio = 10 if args.realtime else 0
    cfg = work / "live.toml"
    cfg.write_text(f'[live]\ncomms = "{topo}"\nprocess_priority = {prio}\n'
                   f"[central]\ntrial_duration = {duration}\nend_on_success = false\n"
                   "[operator]\nstatus_interval_s = 10.0\n")
    load_before = os.getloadavg()
    probes = PeerProbes()
    probes.start()

    def engaged_watch(procs: dict) -> None:
        def run() -> None:
            rec = work / "out" / "recommender.jsonl"
            while not probes.stop.is_set():
                if rec.is_file() and '"to":"engaged"' in rec.read_text():
                    probes.loop.stats.reset()  # peer statistics over the engaged part only
                    probes.lat.clear()
                    probes.active = True
                    return
                time.sleep(0.1)

        threading.Thread(target=run, daemon=True).start()

    t0 = time.monotonic()
    summary = launch(str(cfg), work / "out", timeout=duration + 240.0, on_started=engaged_watch)
    wall = time.monotonic() - t0
    probes.active = False
    peer_periods = probes.loop.stats.summary()
    peer_lat = np.array(probes.lat) * 1e6
    probes.close()
    load_after = os.getloadavg()
    av = summary.get("avatar")
    if av is None:
        print(f"the avatar wrote no statistics; run ended: {summary.get('reason')}", file=sys.stderr)
        return 1
    ctl = av["engaged_control_periods"]
    j = av["journal"]
    figures = {
        "period_p50_us": ctl["p50_us"],
        "period_p99_us": ctl["p99_us"],
        "late_fraction": ctl["late_fraction"],
        "latency_p50_us": j["engaged_latency_p50_us"],
        "latency_p99_us": j["engaged_latency_p99_us"],
        "period_max_us": ctl["max_us"],
        "engaged_periods": ctl["count"],
        "missed_ticks": av["threads"]["avatar-control"]["missed"],
        "setpoints_applied_engaged": j.get("engaged_applied", 0),
        "peer_period_p50_us": peer_periods.get("p50_us", float("nan")),
        "peer_period_p99_us": peer_periods.get("p99_us", float("nan")),
        "peer_late_fraction": peer_periods.get("late_fraction", float("nan")),
        "peer_latency_p50_us": float(np.percentile(peer_lat, 50)) if peer_lat.size else float("nan"),
        "peer_latency_p99_us": float(np.percentile(peer_lat, 99)) if peer_lat.size else float("nan"),
        "avatar_cpu_fraction": av["cpu_s"] / wall,
        "haptic_cpu_fraction": summary["haptic"]["cpu_s"] / wall,
        "load_before_1min": load_before[0],
        "load_after_1min": load_after[0],
    }
    print(f"live run: {summary['reason']}, exit codes {summary['exit_codes']}, {wall:.0f} s wall, trial {duration:.0f} s, "
          f"scheduling {'SCHED_RR 10' if prio else 'normal'}")
    print(f"avatar 1 kHz control while engaged: period p50 {figures['period_p50_us']:.0f} us, p99 {figures['period_p99_us']:.0f} us, "
          f"max {figures['period_max_us']:.0f} us, {100 * figures['late_fraction']:.2f} % over 2 ms "
          f"({ctl['count']} periods, {figures['missed_ticks']} ticks skipped beyond the catch-up)")
    print(f"handle -> robot command latency: p50 {figures['latency_p50_us']:.0f} us, p99 {figures['latency_p99_us']:.0f} us "
          f"over {figures['setpoints_applied_engaged']} setpoints")
    print(f"peers (same run): bare 1 kHz sleep loop p50 {figures['peer_period_p50_us']:.0f} us, p99 "
          f"{figures['peer_period_p99_us']:.0f} us, {100 * figures['peer_late_fraction']:.2f} % over 2 ms; raw UDP one-way "
          f"p50 {figures['peer_latency_p50_us']:.0f} us, p99 {figures['peer_latency_p99_us']:.0f} us")
    print(f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after, on {len(os.sched_getaffinity(0))} cpus")
    import mujoco
    import msgpack
    import numba

    result = {
        "benchmark": "live",
        "figures": {k: (round(float(v), 4) if isinstance(v, (int, float, np.floating)) else v) for k, v in figures.items()},
        "peer": "same run: bare 1 kHz time.sleep loop thread (scheduling floor) and raw loopback UDP one-way latency at 800 Hz (network floor)",
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "mujoco": mujoco.__version__,
                     "numba": numba.__version__, "msgpack": ".".join(map(str, msgpack.version)),
                     "cpus": str(len(os.sched_getaffinity(0)))},
        "quick": args.quick,
        "scheduling": "SCHED_RR 10" if prio else "normal",
    }
    if not args.keep:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"run directory kept: {work}")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
