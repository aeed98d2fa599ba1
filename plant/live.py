"""The live runtime (ARCHITECTURE.md "runtimes own time", thesis 3.1, 3.5, 4.4): device
processes and the central controller as separate OS processes that talk MsgPack over UDP
(:mod:`teleonudge.plant.comms`), paced by the wall clock.

This module holds what every live process shares; the processes themselves are in
:mod:`~teleonudge.plant.live_avatar`, :mod:`~teleonudge.plant.live_haptic`,
:mod:`~teleonudge.plant.live_central` and :mod:`~teleonudge.plant.live_console`, the launcher
(``teleonudge live``, ``teleonudge device NAME``) in :mod:`~teleonudge.plant.live_cli`, the
hardware backends in :mod:`~teleonudge.plant.hardware_franka` and
:mod:`~teleonudge.plant.hardware_sigma`. Configuration: ``configs/plant/live.toml`` (and the
lab example ``lab.toml``); the topology and the shared HMAC key are the comms layer's
(``configs/plant/comms.toml``; ``python -m teleonudge.plant.comms keygen PATH``).

**Scheduling.** On a shared or loaded machine a process that is not scheduled for 100 ms
looks dead to its peers (the watchdogs are 100 ms). ``live.process_priority`` runs every
thread of a live process with SCHED_RR (threads inherit it). All threads of a process share
the interpreter lock, so they share one priority: a normal-priority thread preempted while
it holds the lock would block the real-time ones (priority inversion through the GIL; seen
as 100 ms stalls of the haptic process when the follower ran at normal priority, and as
seconds-long stalls of the central controller when its perception thread did).

**Three threads per device (3.1.1).** :class:`LiveDevice` runs a *state* thread at 100 Hz
(the device's :class:`~teleonudge.plant.state_machines.DeviceStateMachine`, local safety,
``device_status``), a *data* thread at up to 800 Hz (latest packets -> command variables,
device state -> the network) and a *control* thread at 1 kHz that reads its setpoints from
shared state under a lock. The control laws are the lockstep plant's compiled functions
(:mod:`~teleonudge.plant.arm_control`, :mod:`~teleonudge.plant.haptic`,
:mod:`~teleonudge.plant.device`); only the wiring differs.

**Safety.** Each device decides alone: its local machine gets ``peer_connected`` from its
own watchdogs (the central link always; the teleoperation link while engaged or paused), so
losing a peer drops it to ``standby`` (a safe hold) without the supervisor's help, and the
control thread checks the age of its setpoint on *every* tick, so the hold is in force one
control period after the watchdog fires. Setpoints carry the sender's (session, sequence
number): the control thread applies one only if it is newer than the last it applied and
younger than the watchdog; the comms layer already drops replayed and out-of-order frames,
this is the second line, and its counters are what the fault tests read.

**Time.** Log rows use one time base for all processes: seconds since the run's *epoch*, a
wall-clock time the launcher hands to every process (``--epoch``), read through the
monotonic clock (:class:`LogClock`), so rows of different processes interleave on one axis
(on one machine exactly; across machines as well as their clocks are synchronised).

**Messages beyond the core schemas.** The live plant adds four message types to
:func:`~teleonudge.plant.comms.default_schemas` (:func:`live_schemas`): ``task_target``
(central -> haptic, operator: the guidance target and the tool offset, 4.3.2), ``task_status``
(central -> operator: gauges and trial progress), ``haptic_aux`` (haptic -> central: the
operator wrench when it is known, the handle's workspace margin) and ``console_relay``
(central -> haptic: the console's clutch).
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import (
    ParameterError,
    build,
    load_toml,
    packaged_config_path,
    require_choice,
    require_nonnegative,
    require_positive,
    require_range,
)
from teleonudge.models.vocabulary import AssistRanges

from . import comms
from .comms import (
    DeviceType,
    EndpointConfig,
    FaultConfig,
    FieldKind,
    FieldSpec,
    Message,
    Schema,
    SchemaRegistry,
)
from .state_machines import Device, DeviceInputs, DeviceStateMachine, GlobalState, LocalState, TransitionRecord

__all__ = [
    "live_schemas",
    "freeze_startup_heap",
    "free_udp_ports",
    "pin_numeric_threads",
    "DeviceRates",
    "AvatarSettings",
    "HapticSettings",
    "CentralSettings",
    "ConsoleSettings",
    "LiveSettings",
    "LiveConfig",
    "LogClock",
    "RateStats",
    "PeriodicLoop",
    "LiveDevice",
    "make_endpoint",
    "write_topology",
    "DEVICE_NAMES",
]

log = logging.getLogger(__name__)

#: the live processes, by endpoint name (configs/plant/comms.toml)
DEVICE_NAMES: tuple[str, ...] = ("central", "avatar", "haptic", "operator")


# --------------------------------------------------------------------------------------------
# schemas of the live plant
# --------------------------------------------------------------------------------------------


def _f(name: str, kind: FieldKind, **kw: Any) -> FieldSpec:
    return FieldSpec(name, kind, **kw)


def live_schemas(assist_ranges: AssistRanges | None = None) -> SchemaRegistry:
    """The core schemas plus the live plant's ``task_target``, ``task_status``, ``haptic_aux``
    and ``console_relay`` (module docstring). Every endpoint of a live run uses this registry."""
    reg = comms.default_schemas(assist_ranges)
    R, I, B, V = FieldKind.real, FieldKind.integer, FieldKind.boolean, FieldKind.vector
    c = frozenset({DeviceType.central})
    reg = reg.with_schema(Schema("task_target", 1, c, (
        _f("target_position", V, unit="m", lo=-3.0, hi=3.0, length=3, doc="TCP target position in {W}"),
        _f("target_orientation", V, lo=-1.0, hi=1.0, length=4, unit_norm=True, doc="TCP target quaternion (w, x, y, z)"),
        _f("tool_target", V, unit="m", lo=-3.0, hi=3.0, length=3, doc="where the tool point (peg tip) should go"),
        _f("tool_offset", R, unit="m", lo=0.0, hi=0.5, doc="TCP -> tool point along the TCP z axis"),
        _f("valid", B, doc="False: no target (guidance off, poses are placeholders)"),
        _f("target_part", I, lo=-1, hi=1023, doc="index of the target part in the task, -1: none"),
    ), doc="guidance target of the task coordinator (4.3.2) for the haptic device and the operator"))
    reg = reg.with_schema(Schema("task_status", 1, c, (
        _f("trial_index", I, lo=0, hi=2**31 - 1),
        _f("trial_time", R, unit="s", lo=0.0, hi=1e7, doc="time since the trial started (0 before)"),
        _f("trial_duration", R, unit="s", lo=0.0, hi=1e7),
        _f("distance", R, unit="m", lo=0.0, hi=100.0, doc="tool point to its target (100: no target)"),
        _f("contact_force", R, unit="N", lo=0.0, hi=1e4, doc="|external force| at the TCP"),
        _f("tcp_speed", R, unit="m/s", lo=0.0, hi=100.0),
        _f("insertion_depth", R, unit="m", lo=-10.0, hi=10.0, doc="tool point below the hole mouth"),
        _f("success", B),
        _f("trial_done", B, doc="the trial ended (duration, or success + hold)"),
        _f("decisions", I, lo=0, hi=2**31 - 1),
        _f("fallbacks", I, lo=0, hi=2**31 - 1),
        _f("data_age", R, unit="s", lo=0.0, hi=1e7, doc="age of the freshest perception (1e7: none)"),
    ), doc="gauges and trial progress for the operator console"))
    reg = reg.with_schema(Schema("haptic_aux", 1, frozenset({DeviceType.haptic}), (
        _f("operator_wrench", V, unit="N, N m", lo=-200.0, hi=200.0, length=6, doc="wrench the operator applies (simulated operators)"),
        _f("operator_wrench_known", B, doc="False on hardware: the sigma.7 does not measure the hand's force"),
        _f("workspace_margin", R, lo=-10.0, hi=1.0, doc="1 - distance to the workspace boundary (cylinder), 1 at the centre"),
    ), doc="what the central controller's snapshot needs from the haptic device beyond haptic_state"))
    reg = reg.with_schema(Schema("console_relay", 1, c, (
        _f("clutch", B, doc="console clutch state (toggled by its 'clutch' command)"),
        _f("command_id", I, lo=0, hi=2**31 - 1, doc="operator command_id of the last relayed toggle"),
    ), doc="console commands the central controller relays to the haptic device"))
    return reg


# --------------------------------------------------------------------------------------------
# configuration (configs/plant/live.toml)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DeviceRates:
    """Thread rates of one device process (3.1.1) [Hz]."""

    state_rate_hz: float = 100.0
    data_rate_hz: float = 800.0
    control_rate_hz: float = 1000.0

    def __post_init__(self) -> None:
        require_range("state_rate_hz", self.state_rate_hz, 1.0, 1000.0)
        require_range("data_rate_hz", self.data_rate_hz, 1.0, 1000.0)
        require_range("control_rate_hz", self.control_rate_hz, 1.0, 5000.0)


def _triple(name: str, v: Any) -> tuple[float, float, float]:
    t = tuple(float(x) for x in v)
    if len(t) != 3 or not all(math.isfinite(x) for x in t):
        raise ParameterError(f"{name} must be 3 finite numbers, got {v!r}")
    return t  # type: ignore[return-value]


@dataclasses.dataclass(frozen=True)
class AvatarSettings:
    """``[avatar]``: the arm + head + gripper process."""

    backend: str = "mujoco"  # "mujoco" (simulation) or "franka" (pylibfranka, the hardware extra)
    franka_host: str = ""  # robot address for the franka backend
    rates: DeviceRates = dataclasses.field(default_factory=DeviceRates)
    setpoint_timeout_s: float = 0.1  # teleop watchdog: a handle setpoint older than this is not applied [s]
    max_catchup_ticks: int = 5  # simulation: a late control tick runs at most this many physics steps
    realtime_priority: int = 0  # SCHED_FIFO priority of the control thread (0: normal scheduling)
    home_offset: tuple[float, float, float] = (0.0, 0.0, 0.05)  # home pose = start pose + this, {W} [m]
    origin_position_tolerance: float = 0.005  # [m] "at the origin pose"
    origin_speed_tolerance: float = 0.01  # [m/s]
    hold_speed: float = 0.02  # [m/s] TCP speed below which a safe hold counts as settled (reported)
    head_rate_hz: float = 200.0  # head control + sensor rows (in the data thread)
    log_rate_hz: float = 200.0
    handle_to_world_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # R_WH (as [runtime])

    def __post_init__(self) -> None:
        require_choice("avatar.backend", self.backend, ("mujoco", "franka"))
        require_positive("avatar.setpoint_timeout_s", self.setpoint_timeout_s)
        require_range("avatar.max_catchup_ticks", self.max_catchup_ticks, 1, 100)
        require_range("avatar.realtime_priority", self.realtime_priority, 0, 99)
        object.__setattr__(self, "home_offset", _triple("avatar.home_offset", self.home_offset))
        object.__setattr__(self, "handle_to_world_rpy_deg", _triple("avatar.handle_to_world_rpy_deg", self.handle_to_world_rpy_deg))
        for n in ("origin_position_tolerance", "origin_speed_tolerance", "hold_speed", "head_rate_hz", "log_rate_hz"):
            require_positive(f"avatar.{n}", getattr(self, n))
        if self.head_rate_hz > self.rates.data_rate_hz or self.log_rate_hz > self.rates.data_rate_hz:
            raise ParameterError("avatar.head_rate_hz and log_rate_hz run in the data thread: they must not exceed its rate")
        if self.backend == "franka" and not self.franka_host:
            raise ParameterError("avatar.franka_host must name the robot when avatar.backend = 'franka'")


@dataclasses.dataclass(frozen=True)
class HapticSettings:
    """``[haptic]``: the haptic device process and the simulated operator driving it."""

    backend: str = "virtual"  # "virtual" (device.py) or "sigma7" (Force Dimension SDK, the hardware extra)
    operator: str = "follower"  # "follower", "scripted" or "none" (a human holds a real handle)
    rates: DeviceRates = dataclasses.field(default_factory=DeviceRates)
    feedback_timeout_s: float = 0.1  # robot feedback older than this: nothing rendered [s]
    realtime_priority: int = 0
    log_rate_hz: float = 200.0
    handle_to_world_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    origin_position_tolerance: float = 0.005
    origin_speed_tolerance: float = 0.01

    def __post_init__(self) -> None:
        require_choice("haptic.backend", self.backend, ("virtual", "sigma7"))
        require_choice("haptic.operator", self.operator, ("follower", "scripted", "none"))
        if self.backend == "virtual" and self.operator == "none":
            raise ParameterError("haptic.operator = 'none' needs a real handle (backend = 'sigma7'): nobody moves a virtual one")
        require_positive("haptic.feedback_timeout_s", self.feedback_timeout_s)
        require_range("haptic.realtime_priority", self.realtime_priority, 0, 99)
        require_positive("haptic.log_rate_hz", self.log_rate_hz)
        object.__setattr__(self, "handle_to_world_rpy_deg", _triple("haptic.handle_to_world_rpy_deg", self.handle_to_world_rpy_deg))
        require_positive("haptic.origin_position_tolerance", self.origin_position_tolerance)
        require_positive("haptic.origin_speed_tolerance", self.origin_speed_tolerance)


@dataclasses.dataclass(frozen=True)
class CentralSettings:
    """``[central]``: the central controller (supervisor, nudge manager, perception)."""

    task: str = "insertion"
    recommender: str = "none"  # a name of teleonudge.studies.recommenders.RECOMMENDERS
    prior: str = ""  # bandit prior file ("" = none)
    trial_duration: float = 60.0  # [s] engaged time after which the trial is done
    end_on_success: bool = True  # the trial is done success_hold after the task succeeded
    success_hold: float = 0.5  # [s]
    perception: str = "simulated"  # "simulated" (stand-in detector) or "apriltag" (camera images)
    manual_nudge_duration: float = 5.0  # [s] lifetime of a console 'nudge' command's cues
    settle_time: float = 0.25  # [s] supervisor settle time over the network (supervisor.toml's is for lockstep)
    seed: int = 0

    def __post_init__(self) -> None:
        require_choice("central.task", self.task, ("insertion",))
        require_positive("central.trial_duration", self.trial_duration)
        require_nonnegative("central.success_hold", self.success_hold)
        require_choice("central.perception", self.perception, ("simulated", "apriltag"))
        require_positive("central.manual_nudge_duration", self.manual_nudge_duration)
        require_range("central.settle_time", self.settle_time, 0.01, 5.0)


@dataclasses.dataclass(frozen=True)
class ConsoleSettings:
    """``[operator]``: the operator console (terminal, headless-capable)."""

    script: str = "trial"  # "trial": run the protocol of live_console; "none": keys only
    status_interval_s: float = 1.0  # headless: one status line this often [s]
    trials: int = 1  # trials to run before homing and stopping
    max_run_s: float = 900.0  # the script stops the system after this long [s]
    max_recoveries: int = 3  # dropouts the script re-runs the handshake for before it stops
    step_timeout_s: float = 60.0  # a protocol step that does not take effect within this stops the run [s]

    def __post_init__(self) -> None:
        require_choice("operator.script", self.script, ("trial", "none"))
        require_positive("operator.status_interval_s", self.status_interval_s)
        require_range("operator.trials", self.trials, 1, 10_000)
        require_positive("operator.max_run_s", self.max_run_s)
        require_range("operator.max_recoveries", self.max_recoveries, 0, 1000)
        require_positive("operator.step_timeout_s", self.step_timeout_s)


@dataclasses.dataclass(frozen=True)
class LiveSettings:
    """``[live]``: topology, keys, interpreter settings, shutdown."""

    comms: str = "plant/comms"  # topology file (packaged name or path)
    key_file: str = ""  # overrides the topology's auth.key_file ("" = keep it)
    switch_interval_s: float = 0.0005  # sys.setswitchinterval in device processes [s] (GIL hand-over)
    shutdown_grace_s: float = 3.0  # the launcher waits this long for a process to exit after SIGINT [s]
    stop_broadcast_s: float = 0.3  # central broadcasts 'stop' this long before it exits [s]
    fault_seed: int = 0  # seed of the injected faults (faults.<endpoint>)
    process_priority: int = 0  # SCHED_RR priority of every thread of a live process (0: normal scheduling)

    def __post_init__(self) -> None:
        require_range("live.switch_interval_s", self.switch_interval_s, 1e-5, 0.1)
        require_range("live.process_priority", self.process_priority, 0, 98)
        require_positive("live.shutdown_grace_s", self.shutdown_grace_s)
        require_nonnegative("live.stop_broadcast_s", self.stop_broadcast_s)


@dataclasses.dataclass(frozen=True)
class LiveConfig:
    """``configs/plant/live.toml`` (see the file for every key and its unit). ``faults`` maps an
    endpoint name to the :class:`~teleonudge.plant.comms.FaultConfig` its *outgoing* datagrams
    suffer (fault-injection runs; empty in normal operation)."""

    live: LiveSettings = dataclasses.field(default_factory=LiveSettings)
    avatar: AvatarSettings = dataclasses.field(default_factory=AvatarSettings)
    haptic: HapticSettings = dataclasses.field(default_factory=HapticSettings)
    central: CentralSettings = dataclasses.field(default_factory=CentralSettings)
    operator: ConsoleSettings = dataclasses.field(default_factory=ConsoleSettings)
    faults: Mapping[str, FaultConfig] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        bad = sorted(set(self.faults) - set(DEVICE_NAMES))
        if bad:
            raise ParameterError(f"faults: {bad} are not live endpoints; allowed: {list(DEVICE_NAMES)}")
        object.__setattr__(self, "faults", dict(self.faults))

    @classmethod
    def load(cls, source: str | Path | None = None) -> LiveConfig:
        """Read a live config (default: packaged ``plant/live``; or a path)."""
        path = packaged_config_path("plant/live") if source is None else source
        return build(cls, load_toml(path), str(path))

    def comms_source(self) -> str | Path:
        """The topology file, resolved against the packaged configs when it is a bare name."""
        src = self.live.comms
        p = Path(src).expanduser()
        if p.is_file():
            return p
        return packaged_config_path(src)

    def endpoint_config(self, name: str) -> EndpointConfig:
        """The :class:`EndpointConfig` of ``name`` with ``live.key_file`` applied."""
        ec = comms.load_endpoint_config(name, self.comms_source())
        if self.live.key_file:
            ec = dataclasses.replace(ec, auth=dataclasses.replace(ec.auth, key_file=self.live.key_file))
        return ec


def free_udp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """``n`` distinct UDP ports free on ``host`` right now (bound together, then released), for
    a loopback topology (:func:`write_topology`) in tests and benchmarks."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind((host, 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def write_topology(path: str | Path, ports: Mapping[str, int], key_file: str | Path | None,
                   *, auth: bool = True, watchdog_s: float | None = None) -> Path:
    """Write a copy of the packaged topology with other ``ports`` (endpoint -> port) and key file
    (tests, benchmarks, several setups on one machine). Returns the path."""
    base = load_toml(packaged_config_path("plant/comms"))
    lines = ["[auth]", f"enabled = {'true' if auth else 'false'}"]
    kf = key_file if key_file is not None else base["auth"]["key_file"]
    lines.append(f'key_file = "{kf}"')
    lines.append("[link]")
    for k, v in base.get("link", {}).items():
        if k == "watchdog_s" and watchdog_s is not None:
            v = watchdog_s
        lines.append(f"{k} = {_toml_value(v)}")
    for name, e in base["endpoints"].items():
        lines.append(f"[endpoints.{name}]")
        for k, v in e.items():
            if k == "port":
                v = int(ports.get(name, v))
            lines.append(f"{k} = {_toml_value(v)}")
    p = Path(path)
    p.write_text("\n".join(lines) + "\n")
    return p


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def make_endpoint(config: LiveConfig, name: str, *, key: bytes | None = None, rng_seed: int | None = None) -> comms.Endpoint:
    """The endpoint of process ``name`` with the live schemas; with ``faults.<name>`` set, its
    outgoing datagrams go through a seeded :class:`~teleonudge.plant.comms.FaultyTransport`."""
    ec = config.endpoint_config(name)
    transport = None
    faults = config.faults.get(name)
    if faults is not None:
        inner = comms.UdpTransport(ec.host, ec.port, receive_buffer_bytes=ec.link.receive_buffer_bytes)
        seed = config.live.fault_seed if rng_seed is None else rng_seed
        transport = comms.FaultyTransport(inner, faults, np.random.default_rng([seed, DEVICE_NAMES.index(name)]))
        log.warning("endpoint %s: injecting faults %s", name, faults)
    return comms.Endpoint(ec, key=key, transport=transport, schemas=live_schemas())


# --------------------------------------------------------------------------------------------
# time and loop statistics
# --------------------------------------------------------------------------------------------


class LogClock:
    """Seconds since the run's epoch (a wall-clock time, :func:`time.time` seconds) read through
    the monotonic clock: non-decreasing, and shared by all processes of a run on one machine."""

    def __init__(self, epoch: float | None = None) -> None:
        self.epoch = time.time() if epoch is None else float(epoch)
        if not math.isfinite(self.epoch):
            raise ParameterError(f"epoch = {epoch!r} must be a finite wall-clock time [s]")
        self._offset = (time.time() - time.monotonic()) - self.epoch

    def t(self) -> float:
        """Log time [s]."""
        return time.monotonic() + self._offset

    def of_monotonic(self, mono: float) -> float:
        """Log time of a monotonic-clock reading [s]."""
        return mono + self._offset

    def of_wall(self, wall: float) -> float:
        """Log time of a wall-clock reading (e.g. a message's ``timestamp``) [s]."""
        return wall - self.epoch


class RateStats:
    """Periods of a periodic loop [ns] in a preallocated ring (the latest ``capacity``), with
    counts of late periods (> ``late_factor`` x nominal) and missed deadlines."""

    def __init__(self, rate_hz: float, capacity: int = 1 << 17, late_factor: float = 2.0) -> None:
        self.nominal_ns = int(round(1e9 / rate_hz))
        self.late_ns = int(self.nominal_ns * late_factor)
        self._ring = np.zeros(int(capacity), dtype=np.int64)
        self._n = 0
        self._last: int | None = None
        self.late = 0
        self.missed = 0  # ticks skipped because the loop fell more than a period behind
        self.errors = 0

    def record(self, now_ns: int) -> None:
        if self._last is not None:
            dt = now_ns - self._last
            self._ring[self._n % self._ring.size] = dt
            self._n += 1
            if dt > self.late_ns:
                self.late += 1
        self._last = now_ns

    def reset(self) -> None:
        """Forget everything recorded so far (e.g. to measure one phase of a run)."""
        self._n = 0
        self._last = None
        self.late = self.missed = self.errors = 0

    def gap(self) -> None:
        """The next :meth:`record` starts a new run (no period across the gap)."""
        self._last = None

    def periods(self) -> np.ndarray:
        """The recorded periods [ns], oldest first."""
        n = min(self._n, self._ring.size)
        if self._n <= self._ring.size:
            return self._ring[:n].copy()
        k = self._n % self._ring.size
        return np.concatenate([self._ring[k:], self._ring[:k]])

    def summary(self) -> dict[str, float]:
        p = self.periods()
        if p.size == 0:
            return {"count": 0, "late": self.late, "missed": self.missed, "errors": self.errors}
        us = p / 1e3
        return {
            "count": int(self._n), "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()), "late": int(self.late), "late_fraction": float(self.late / max(1, self._n)),
            "missed": int(self.missed), "errors": int(self.errors), "nominal_us": self.nominal_ns / 1e3,
        }


def freeze_startup_heap() -> int:
    """Collect once, then move every object alive now (models, compiled functions, scenes,
    imported modules: ~150k objects) to the interpreter's permanent generation, so the cyclic
    garbage collector's full (generation-2) passes only scan what the loops allocate later.
    Why: a full pass over the start-up heap holds the GIL for ~100 ms here, longer than the
    50 ms teleoperation watchdog, and it fires at unpredictable times in a long-running device
    process. Call it right before the periodic threads start. Returns the frozen object count."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


#: OpenBLAS builds' thread-count setters and getters (numpy's and scipy's wheels bundle their own copies)
_OPENBLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
                     "openblas_set_num_threads")
_OPENBLAS_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
                     "openblas_get_num_threads64_", "openblas_get_num_threads")


def openblas_thread_controls() -> list[tuple[str, Any, Any]]:
    """``(path, get, set)`` thread-count functions of every OpenBLAS loaded in this process
    (found in /proc/self/maps; ``get`` None where the build has no getter); [] where there is
    no /proc (not Linux)."""
    import ctypes

    try:
        with open("/proc/self/maps") as f:
            paths = sorted({ln.split()[-1] for ln in f if "openblas" in ln.lower() and ln.split()[-1].startswith("/")})
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        put = next((getattr(lib, n) for n in _OPENBLAS_SETTERS if hasattr(lib, n)), None)
        if put is not None:
            out.append((path, next((getattr(lib, n) for n in _OPENBLAS_GETTERS if hasattr(lib, n)), None), put))
    return out


def pin_numeric_threads() -> list[str]:
    """Set every OpenBLAS loaded in this process to one thread (:func:`openblas_thread_controls`);
    returns the libraries pinned (none off Linux: the environment variables then). Why: an idle
    OpenBLAS worker spin-waits after each call, and under the real-time process policy it held a
    core at 100 % and starved the other devices for a whole 100 ms round-robin quantum. The
    launcher also exports OPENBLAS/OMP/MKL_NUM_THREADS=1; this covers devices started by hand."""
    pinned = []
    for path, _, put in openblas_thread_controls():
        put(1)
        pinned.append(path)
    return pinned


def set_realtime(priority: int, who: str) -> bool:
    """Give the calling thread SCHED_FIFO ``priority`` (Linux; needs the privilege). Returns
    whether it worked (it logs why not)."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return True
    except (AttributeError, OSError, PermissionError) as exc:
        log.warning("%s: SCHED_FIFO %d not available (%s); running with normal scheduling", who, priority, exc)
        return False


class PeriodicLoop(threading.Thread):
    """A thread calling ``step(now_monotonic, ticks_due)`` at ``rate_hz`` against absolute
    deadlines (no drift). A late tick reports how many periods are due (at most ``max_due``;
    more are skipped and counted as missed), so a simulation can catch up. An exception in
    ``step`` is counted, logged and handed to ``on_error`` (the device's fault input); the loop
    goes on. ``paced=True``: ``step`` blocks on its own clock (e.g. the robot's 1 kHz packets)
    and the loop does not sleep. ``normal_scheduling``: the thread drops a real-time process
    policy (``live.process_priority``) for SCHED_OTHER."""

    def __init__(self, name: str, rate_hz: float, step: Callable[[float, int], None], stop: threading.Event, *,
                 max_due: int = 1, on_error: Callable[[BaseException], None] | None = None,
                 realtime_priority: int = 0, paced: bool = False, capacity: int = 1 << 17,
                 normal_scheduling: bool = False) -> None:
        super().__init__(name=name, daemon=True)
        require_positive(f"{name} rate_hz", rate_hz)
        self.period = 1.0 / rate_hz
        self.step = step
        self.stop_event = stop
        self.max_due = int(max_due)
        self.on_error = on_error
        self.realtime_priority = int(realtime_priority)
        self.paced = paced
        self.stats = RateStats(rate_hz, capacity)
        self.realtime = False
        self.normal_scheduling = normal_scheduling
        self.cpu_s = 0.0  # CPU time of this thread [s] (at exit)

    def run(self) -> None:
        if self.normal_scheduling:
            # CPU-heavy, not latency-critical (a simulated operator, a recommender): under a
            # real-time process policy it would hold a core for whole round-robin quanta
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except (AttributeError, OSError):
                pass
        self.realtime = set_realtime(self.realtime_priority, self.name)
        period = self.period
        clock = time.monotonic
        perf = time.perf_counter_ns
        next_t = clock()
        stats = self.stats
        while not self.stop_event.is_set():
            now = clock()
            due = 1
            if not self.paced:
                behind = now - next_t
                if behind >= period:
                    due = 1 + int(behind / period)
                    if due > self.max_due:
                        stats.missed += due - self.max_due
                        next_t += (due - self.max_due) * period
                        due = self.max_due
            stats.record(perf())
            try:
                self.step(now, due)
            except Exception as exc:  # noqa: BLE001 - a failing tick is a device fault, never a dead thread
                stats.errors += 1
                if stats.errors <= 5 or stats.errors % 1000 == 0:
                    log.exception("%s: step failed (%d so far)", self.name, stats.errors)
                if self.on_error is not None:
                    self.on_error(exc)
            if self.paced:
                continue
            next_t += due * period
            delay = next_t - clock()
            if delay > 0:
                time.sleep(delay)
        self.cpu_s = time.thread_time()


# --------------------------------------------------------------------------------------------
# the device process base
# --------------------------------------------------------------------------------------------


class LiveDevice:
    """Shared skeleton of the device processes: endpoint, local state machine, the three
    threads, events log, orderly shutdown. Subclasses provide ``device_inputs``,
    ``on_state``, ``data_tick``, ``control_tick``, ``status_payload`` and ``close_logs``.

    ``teleop_peer``: the endpoint whose loss matters while engaged or paused (avatar <->
    haptic); the central link matters always."""

    device: Device
    device_type: DeviceType
    teleop_peer: str | None = None

    def __init__(self, name: str, config: LiveConfig, rates: DeviceRates, *, out: str | Path | None,
                 clock: LogClock, key: bytes | None = None, endpoint: comms.Endpoint | None = None,
                 realtime_priority: int = 0, overwrite: bool = False) -> None:
        self.name = name
        self.config = config
        self.rates = rates
        self.clock = clock
        self.out = None if out is None else Path(out)
        self.endpoint = endpoint if endpoint is not None else make_endpoint(config, name, key=key)
        self.machine = DeviceStateMachine(self.device)
        self.lock = threading.Lock()
        self.stop_event = threading.Event()
        self.fault = False
        self.fault_reason = ""
        self.faults: set[str] = set()
        self.estop = False
        self.central_seq_seen = 0
        self.requested: GlobalState | None = None
        self.rejected_central_states = 0
        self._shutdown = threading.Event()
        self.events: Any = None
        if self.out is not None:
            from .logs import RecommenderLogWriter

            self.out.mkdir(parents=True, exist_ok=True)
            self.events = RecommenderLogWriter(self.out / f"{name}_events.jsonl", overwrite=overwrite)
        self._events_lock = threading.Lock()
        self.realtime_priority = realtime_priority
        self.threads: list[PeriodicLoop] = []

    # -- events ---------------------------------------------------------------------------------
    def note(self, text: str, **fields: Any) -> None:
        """A ``note`` record in this device's events log (thread-safe)."""
        log.info("%s: %s %s", self.name, text, fields if fields else "")
        if self.events is None:
            return
        with self._events_lock:
            self.events.note(self.clock.t(), text, **fields)

    def _log_transitions(self, records: list[TransitionRecord]) -> None:
        if not records:
            return
        for r in records:
            log.info("%s: %s -> %s (%s)", r.machine, r.prev, r.next, r.reason)
        if self.events is None:
            return
        with self._events_lock:
            for r in records:
                self.events.transition(r)

    def set_fault(self, fault: str, reason: str) -> None:
        """Raise a device fault (the local machine goes to error; cleared by a standby request
        once the cause is gone, see :meth:`clear_fault`)."""
        if fault not in self.faults:
            self.note(f"fault raised: {fault}", reason=reason)
        self.faults.add(fault)
        self.fault = True
        self.fault_reason = reason

    def clear_fault(self, fault: str) -> None:
        if fault in self.faults:
            self.faults.discard(fault)
            self.note(f"fault cleared: {fault}")
        self.fault = bool(self.faults)

    # -- threads ----------------------------------------------------------------------------------
    def peer_connected(self, state: LocalState) -> bool:
        """The watchdog input of the local machine (class docstring)."""
        ep = self.endpoint
        if not ep.peer_alive("central"):
            return False
        if self.teleop_peer is not None and state in (LocalState.engaged, LocalState.pause):
            # the control thread's own watchdog (setpoint / feedback age) counts as well: once
            # it has latched the hold, the machine leaves engaged (no "engaged but held")
            return ep.peer_alive(self.teleop_peer) and not self.teleop_lost()
        return True

    def teleop_lost(self) -> bool:
        """True while the control thread holds because its teleoperation input went stale."""
        return False

    def _requested(self) -> GlobalState | None:
        r = self.endpoint.latest("central", "central_state")
        if r is None:
            return None
        try:
            g = GlobalState(r.device_state.value)
        except ValueError:  # "error" is a local state only: a central that sends it is broken
            self.rejected_central_states += 1
            return None
        self.central_seq_seen = r.seq
        return g

    def state_tick(self, now: float, due: int) -> None:
        """The state thread (100 Hz): the local machine and ``device_status``."""
        t = self.clock.t()
        prev = self.machine.state
        requested = self._requested()
        alive = self.peer_connected(prev)
        self.requested = requested if alive else None
        inputs = self.device_inputs(requested if alive else None, alive)
        new = self.machine.update(inputs, t)
        self._log_transitions(self.machine.pop_records())
        self.on_state(prev, new, t)
        self.publish_status(new)

    def publish_status(self, state: LocalState) -> None:
        connected = [DeviceType(p).value for p, ok in self.endpoint.connected().items() if ok and p in DeviceType._value2member_map_]
        payload = {
            "faults": sorted(self.faults),
            "connected": sorted(connected),
            "at_origin": bool(self.at_origin()),
            "at_home": bool(self.at_home()),
            "central_seq_seen": int(self.central_seq_seen),
        }
        # to the central controller only (the devices do not read each other's status), at the
        # state rate (the link would resend it at its 800 Hz otherwise)
        self.endpoint.publish(Message("device_status", self.device_type, state, time.time(), payload), to=["central"],
                              max_rate_hz=self.rates.state_rate_hz)

    def device_inputs(self, requested: GlobalState | None, peer_connected: bool) -> DeviceInputs:
        return DeviceInputs(requested=requested, peer_connected=peer_connected, fault=self.fault, estop=self.estop,
                            at_origin=self.at_origin(), at_home=self.at_home())

    def at_origin(self) -> bool:
        return True

    def at_home(self) -> bool:
        return False

    def on_state(self, prev: LocalState, new: LocalState, t: float) -> None:
        """React to the local state (set the control mode). Called every state tick."""

    def data_tick(self, now: float, due: int) -> None:  # pragma: no cover - overridden
        pass

    def control_tick(self, now: float, due: int) -> None:  # pragma: no cover - overridden
        pass

    def _on_error(self, where: str) -> Callable[[BaseException], None]:
        def handler(exc: BaseException) -> None:
            self.set_fault("driver_error", f"{where}: {type(exc).__name__}: {exc}")
        return handler

    def make_threads(self) -> list[PeriodicLoop]:
        r = self.rates
        return [
            PeriodicLoop(f"{self.name}-state", r.state_rate_hz, self.state_tick, self.stop_event, on_error=self._on_error("state")),
            PeriodicLoop(f"{self.name}-data", r.data_rate_hz, self.data_tick, self.stop_event, on_error=self._on_error("data")),
            PeriodicLoop(f"{self.name}-control", r.control_rate_hz, self.control_tick, self.stop_event,
                         on_error=self._on_error("control"), realtime_priority=self.realtime_priority,
                         max_due=self.max_due()),
        ]

    def max_due(self) -> int:
        return 1

    def start(self) -> None:
        self.note("device started", endpoint=self.name, address=list(self.endpoint.address), session=self.endpoint.session)
        self.threads = self.make_threads()
        self.pinned_blas = pin_numeric_threads()
        self.frozen_objects = freeze_startup_heap()
        for th in self.threads:
            th.start()

    def request_shutdown(self) -> None:
        self._shutdown.set()

    @property
    def shutdown_requested(self) -> bool:
        return self._shutdown.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a shutdown is requested (signal or :meth:`request_shutdown`)."""
        return self._shutdown.wait(timeout)

    def stop(self) -> dict[str, Any]:
        """Safe hold, join the threads, flush and close logs and the endpoint; returns stats."""
        self.before_stop()
        self.stop_event.set()
        for th in self.threads:
            th.join(2.0)
        stats = self.stats()
        self.note("device stopped", threads={th.name: th.stats.summary() for th in self.threads},
                  comms=self.endpoint.counters())
        self.close_logs()
        if self.events is not None:
            with self._events_lock:
                self.events.close()
        self.endpoint.close()
        return stats

    def before_stop(self) -> None:
        """Bring the device into its safe hold before the threads stop."""

    def close_logs(self) -> None:
        pass

    def stats(self) -> dict[str, Any]:
        return {
            "device": self.name,
            "final_state": self.machine.state.value,
            "threads": {th.name: th.stats.summary() for th in self.threads},
            "thread_cpu_s": {th.name: th.cpu_s for th in self.threads},
            "realtime": {th.name: th.realtime for th in self.threads},
            "comms": self.endpoint.counters(),
            "rejected_central_states": self.rejected_central_states,
            "cpu_s": time.process_time(),
            "pid": os.getpid(),
        }


def install_signal_handlers(request_shutdown: Callable[[], None]) -> None:
    """SIGINT / SIGTERM request an orderly shutdown (main thread only)."""

    def handler(signum: int, frame: Any) -> None:
        request_shutdown()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def configure_interpreter(config: LiveConfig) -> bool:
    """Process-wide settings for a live process, before any thread starts: a short GIL switch
    interval (the control thread gets the interpreter back quickly from the Python-heavy
    threads) and, with ``live.process_priority``, SCHED_RR for the process — the threads
    created afterwards (comms included) inherit it, so other programs on the machine cannot
    starve the watchdogs. Returns whether the priority was set."""
    sys.setswitchinterval(config.live.switch_interval_s)
    prio = config.live.process_priority
    if prio <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(prio))
        return True
    except (AttributeError, OSError, PermissionError) as exc:
        log.warning("live.process_priority = %d: SCHED_RR not available (%s); normal scheduling", prio, exc)
        return False


def load_key_for(config: LiveConfig, name: str) -> bytes | None:
    """The HMAC key of endpoint ``name`` (None when authentication is off by configuration)."""
    ec = config.endpoint_config(name)
    if not ec.auth.enabled:
        return None
    return comms.load_key(ec.auth.key_file, ec.auth.min_key_bytes)

