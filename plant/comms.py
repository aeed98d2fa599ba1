"""UDP + MsgPack communication layer of the live plant (thesis 3.1.2).

Every device process (operator interface, haptic device, avatar) and the central controller owns
one :class:`Endpoint`. An endpoint publishes the latest message of each type at a fixed rate and
keeps the latest *accepted* message of each type from each allow-listed peer; the control and
state threads read from it under a lock and never block on the network.

Layers, from the inside out (the inner ones are pure, so they can be fuzzed without sockets):

1. **Schemas** (:class:`Schema`, :class:`FieldSpec`, :data:`DEFAULT_SCHEMAS`): one explicit,
   versioned schema per message type; every field is checked for its wire type, size, finiteness,
   range, vector length, unit norm (quaternions) and enumeration.
2. **Codec**: :func:`encode` (frame, key) -> datagram and :func:`parse` (datagram, key, policy)
   -> :class:`Frame` or :class:`Rejection`. The wire format is::

       offset 0  b"TN"               magic
              2  u8  wire version     (WIRE_VERSION = 1)
              3  u8  flags            bit 0: an HMAC-SHA256 tag follows the body
              4  u16 body length      big endian
              6  body                 MsgPack array, see ENVELOPE_FIELDS
         6 + n  32-byte tag          HMAC-SHA256(key, header + body), if flag bit 0

   The tag is checked before the body is unpacked, so an unauthenticated sender never reaches the
   MsgPack parser. The explicit length makes truncation detectable before the MAC.
3. **Admission** (:class:`ReceiverState`, :func:`decode`): per-peer replay window over sequence
   numbers, session (epoch) handling for restarted senders, latest-packet-wins per message type,
   rejection counters by :class:`Reason`, and per-peer monitoring (last seen, rate, loss from
   sequence gaps, :meth:`ReceiverState.peer_alive` for the watchdogs).
4. **Transport**: :class:`UdpTransport` (a UDP socket, loopback by default) and
   :class:`FaultyTransport` (seeded loss, duplication, reordering and delay, for fault tests).
5. **Endpoint**: send thread at a fixed rate (up to 800 Hz), event-driven receive thread,
   ``publish(msg)`` / ``latest(peer, msg_type)`` / ``peer_alive(peer)``; ``close()`` joins.

Sequence numbers and sessions. A sender draws one *session* id when it starts
(``time.time_ns()``, so a restarted process has a larger one) and numbers every frame it sends
with a sequence number that starts at 1 and increases by one per frame, across all message types.
A receiver keeps, per peer, the current session, the highest sequence number seen and a bitmap of
the last ``replay_window`` numbers. A frame from an older session, a number already seen, or a
number older than the window is a **replay**; a number never seen but older than the newest
accepted frame *of the same type* is **out of order** and dropped (latest-packet-wins: teleoperation
wants the newest state, 3.1.2). A frame with a *larger* session is a restart: the peer's window and
its latest messages are reset and the new session is adopted, so a restarted peer rejoins without
any handshake. A receiver that restarts adopts the first authenticated session it hears; the
``max_clock_skew_s`` check on the sender's wall-clock ``sent_at`` bounds what a recorded stream
could replay to it (to the skew window; see :class:`LinkSettings`).

Authentication is ON by default: HMAC-SHA256 with a shared key read from a key file that must
exist, hold at least 32 bytes (hex text) and be private to its owner (mode 0600); otherwise the
endpoint refuses to start with a message saying what to do. It is OFF only when
``auth.enabled = false`` is set explicitly. With one shared key every key holder can claim any
peer name; the allow-list (name, device type and source address) limits who is *listened to*, not
who could forge (per-link keys are not implemented).

A sender repeats the latest published message of each type every tick, but only for
``publish_timeout_s`` after it was published: a hung publisher falls silent, so its peers'
watchdogs fire instead of receiving fresh sequence numbers on stale data.

Run ``python -m teleonudge.plant.comms keygen PATH`` to create a key file.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import heapq
import hmac
import logging
import math
import os
import re
import secrets
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any, Protocol

import msgpack
import numpy as np

from teleonudge.models.config import (
    ConfigError,
    ParameterError,
    build,
    load_toml,
    packaged_config_path,
    require_finite,
    require_nonnegative,
    require_positive,
    require_range,
)
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistRanges, Cue
from teleonudge.plant.state_machines import Command, LocalState

__all__ = [
    # vocabulary
    "DeviceType",
    "DeviceState",
    "Fault",
    "OPERATOR_COMMANDS",
    "TaskKind",
    "Reason",
    # schemas
    "FieldKind",
    "FieldSpec",
    "Schema",
    "SchemaRegistry",
    "SchemaError",
    "DEFAULT_SCHEMAS",
    "default_schemas",
    "ENVELOPE_FIELDS",
    # messages and codec
    "Message",
    "Frame",
    "Received",
    "Rejection",
    "validate_message",
    "encode",
    "parse",
    "decode",
    "PeerSpec",
    "ReceiverPolicy",
    "ReceiverState",
    "PeerStatus",
    # configuration and keys
    "AuthSettings",
    "LinkSettings",
    "EndpointEntry",
    "CommsFile",
    "EndpointConfig",
    "load_comms_file",
    "load_endpoint_config",
    "KeyFileError",
    "load_key",
    "write_key_file",
    # transports and endpoint
    "Transport",
    "UdpTransport",
    "FaultConfig",
    "FaultInjector",
    "FaultyTransport",
    "Endpoint",
    # fuzzing
    "HostilePacket",
    "hostile_packets",
    "random_payload",
    "random_message",
    "sign_body",
    "WIRE_VERSION",
    "MAGIC",
    "HEADER_SIZE",
    "TAG_SIZE",
]

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------
# vocabulary of the wire
# --------------------------------------------------------------------------------------------


class DeviceType(str, enum.Enum):
    """Who sends a message (thesis 3.1: device processes and the central controller)."""

    central = "central"
    operator = "operator"
    haptic = "haptic"
    avatar = "avatar"
    arm = "arm"
    head = "head"


#: Local device modes of 3.1.1 / 3.5.1 — the state machines' own enum, so the wire and the
#: machines cannot drift apart. The central controller sends its global state s_t (a subset of
#: the same names) in the envelope's device_state: ``GlobalState(received.device_state.value)``.
DeviceState = LocalState


class Fault(str, enum.Enum):
    """Device-level faults a device reports in ``device_status`` (3.5.1)."""

    watchdog = "watchdog"
    comm_loss = "comm_loss"
    driver_error = "driver_error"
    emergency_stop = "emergency_stop"
    joint_limit = "joint_limit"
    workspace_limit = "workspace_limit"
    force_limit = "force_limit"
    calibration = "calibration"


#: Commands the operator console may send: "none" (nothing yet), the supervisor's commands
#: (:class:`~teleonudge.plant.state_machines.Command`), and the console-level "clutch" (to the
#: haptic device) and "nudge" (a manual nudge for the nudge manager, with its cues).
OPERATOR_COMMANDS: tuple[str, ...] = ("none", *(c.value for c in Command), "clutch", "nudge")


class TaskKind(str, enum.Enum):
    """The task the central controller is running (5.x: gearbox assembly, peg insertion)."""

    none = "none"
    gearbox = "gearbox"
    insertion = "insertion"


class Reason(str, enum.Enum):
    """Why a datagram was rejected. Every rejection increments exactly one counter."""

    malformed = "malformed"  # bad magic/version/flags, trailing bytes, invalid MsgPack
    truncated = "truncated"  # shorter than its header says
    oversized = "oversized"  # longer than max_packet_bytes
    wrong_type = "wrong_type"  # a field has the wrong wire type (str where a float belongs, ...)
    schema_violation = "schema_violation"  # right types, invalid values / shape / enum / fields
    unauthenticated = "unauthenticated"  # no MAC while authentication is required
    bad_mac = "bad_mac"  # MAC does not verify (tampered, wrong key)
    unknown_peer = "unknown_peer"  # sender not on the allow-list, wrong device type or address
    replay = "replay"  # sequence number already seen, older than the window, or old session
    out_of_order = "out_of_order"  # never seen, but older than the latest accepted of its type
    clock_skew = "clock_skew"  # sender wall clock too far from ours (stale recording)


#: wire constants (see the module docstring)
MAGIC = b"TN"
WIRE_VERSION = 1
FLAG_MAC = 0x01
_HEADER = struct.Struct(">2sBBH")
HEADER_SIZE = _HEADER.size
TAG_SIZE = 32
#: largest UDP payload over IPv4
MAX_DATAGRAM = 65507
#: largest session / sequence number (fits a signed 64-bit integer)
MAX_COUNTER = 2**63 - 1
#: order of the body array: what a frame carries, and the Python type each element has on the wire
ENVELOPE_FIELDS: tuple[tuple[str, type], ...] = (
    ("msg_type", str),
    ("version", int),
    ("sender", str),
    ("session", int),
    ("seq", int),
    ("sent_at", float),
    ("device_type", str),
    ("device_state", str),
    ("timestamp", float),
    ("payload", dict),
)
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
#: tolerance on |q| - 1 for unit-norm vectors (quaternions); float64 normalisation is ~1e-16,
#: so 1e-6 only rejects quaternions that were never normalised.
UNIT_NORM_TOL = 1e-6


class SchemaError(ParameterError):
    """An outgoing message does not satisfy its schema (the message names the field)."""


# --------------------------------------------------------------------------------------------
# schemas
# --------------------------------------------------------------------------------------------


class FieldKind(str, enum.Enum):
    real = "real"  # float64, finite, in [lo, hi]
    integer = "integer"  # int, in [lo, hi]
    boolean = "boolean"
    text = "text"  # str of at most `length` characters
    choice = "choice"  # str, one of `choices`
    vector = "vector"  # list of exactly `length` finite floats, each in [lo, hi]
    choice_set = "choice_set"  # list of at most `length` distinct strs, each one of `choices`


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """One payload field: its kind, bounds (unit in ``unit``), size and allowed values."""

    name: str
    kind: FieldKind
    unit: str = ""
    lo: float = -math.inf
    hi: float = math.inf
    length: int = 0
    choices: tuple[str, ...] = ()
    unit_norm: bool = False
    doc: str = ""

    def __post_init__(self) -> None:
        if not _NAME_RE.match(self.name):
            raise ParameterError(f"field name {self.name!r} must match {_NAME_RE.pattern}")
        object.__setattr__(self, "kind", FieldKind(self.kind))
        if self.kind in (FieldKind.real, FieldKind.integer, FieldKind.vector):
            if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo <= self.hi):
                raise ParameterError(
                    f"field {self.name}: numeric fields need finite bounds lo <= hi, got [{self.lo}, {self.hi}]"
                )
        if self.kind in (FieldKind.vector, FieldKind.text, FieldKind.choice_set) and self.length <= 0:
            raise ParameterError(f"field {self.name}: {self.kind.value} needs length > 0")
        if self.kind in (FieldKind.choice, FieldKind.choice_set) and not self.choices:
            raise ParameterError(f"field {self.name}: {self.kind.value} needs choices")
        object.__setattr__(self, "choices", tuple(str(getattr(c, "value", c)) for c in self.choices))
        if self.unit_norm and self.kind is not FieldKind.vector:
            raise ParameterError(f"field {self.name}: unit_norm applies to vectors only")

    def describe(self) -> str:
        k = self.kind
        if k is FieldKind.real:
            shape = f"float in [{self.lo:g}, {self.hi:g}]"
        elif k is FieldKind.integer:
            shape = f"int in [{int(self.lo)}, {int(self.hi)}]"
        elif k is FieldKind.boolean:
            shape = "bool"
        elif k is FieldKind.text:
            shape = f"str, <= {self.length} chars"
        elif k is FieldKind.choice:
            shape = f"one of {list(self.choices)}"
        elif k is FieldKind.vector:
            shape = f"{self.length} floats in [{self.lo:g}, {self.hi:g}]" + (", unit norm" if self.unit_norm else "")
        else:
            shape = f"<= {self.length} distinct of {list(self.choices)}"
        return f"{self.name}: {shape}" + (f" [{self.unit}]" if self.unit else "")


def _real(name: str, lo: float, hi: float, unit: str = "", doc: str = "") -> FieldSpec:
    return FieldSpec(name, FieldKind.real, unit=unit, lo=lo, hi=hi, doc=doc)


def _int(name: str, lo: int, hi: int, doc: str = "") -> FieldSpec:
    return FieldSpec(name, FieldKind.integer, lo=lo, hi=hi, doc=doc)


def _bool(name: str, doc: str = "") -> FieldSpec:
    return FieldSpec(name, FieldKind.boolean, doc=doc)


def _vec(name: str, n: int, bound: float, unit: str = "", *, unit_norm: bool = False, doc: str = "") -> FieldSpec:
    return FieldSpec(name, FieldKind.vector, unit=unit, lo=-bound, hi=bound, length=n, unit_norm=unit_norm, doc=doc)


def _choice(name: str, choices: Iterable[Any], doc: str = "") -> FieldSpec:
    return FieldSpec(name, FieldKind.choice, choices=tuple(choices), doc=doc)


def _choice_set(name: str, choices: Iterable[Any], max_len: int, doc: str = "") -> FieldSpec:
    return FieldSpec(name, FieldKind.choice_set, choices=tuple(choices), length=max_len, doc=doc)


@dataclasses.dataclass(frozen=True)
class Schema:
    """The payload of one message type at one version, and which device types may send it."""

    msg_type: str
    version: int
    senders: frozenset[DeviceType]
    fields: tuple[FieldSpec, ...]
    doc: str = ""

    def __post_init__(self) -> None:
        if not _NAME_RE.match(self.msg_type):
            raise ParameterError(f"msg_type {self.msg_type!r} must match {_NAME_RE.pattern}")
        if not 1 <= self.version <= 255:
            raise ParameterError(f"schema {self.msg_type}: version {self.version} must be in [1, 255]")
        object.__setattr__(self, "senders", frozenset(DeviceType(s) for s in self.senders))
        if not self.senders:
            raise ParameterError(f"schema {self.msg_type}: needs at least one sender device type")
        names = [f.name for f in self.fields]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ParameterError(f"schema {self.msg_type}: duplicate field(s) {dup}")
        object.__setattr__(self, "_by_name", MappingProxyType({f.name: f for f in self.fields}))
        object.__setattr__(self, "_names", frozenset(names))
        object.__setattr__(self, "_checks", tuple((f.name, f, _CHECKERS[f.kind]) for f in self.fields))

    def field(self, name: str) -> FieldSpec:
        return self._by_name[name]  # type: ignore[attr-defined]

    @property
    def field_names(self) -> frozenset[str]:
        return self._names  # type: ignore[attr-defined]

    def describe(self) -> str:
        senders = ", ".join(sorted(s.value for s in self.senders))
        lines = [f"{self.msg_type} v{self.version} (from {senders}): {self.doc}"]
        lines += [f"  - {f.describe()}" for f in self.fields]
        return "\n".join(lines)


class SchemaRegistry:
    """An immutable set of schemas keyed by (msg_type, version)."""

    def __init__(self, schemas: Iterable[Schema]) -> None:
        table: dict[tuple[str, int], Schema] = {}
        for s in schemas:
            key = (s.msg_type, s.version)
            if key in table:
                raise ParameterError(f"schema {s.msg_type} v{s.version} registered twice")
            table[key] = s
        self._table = MappingProxyType(table)
        latest: dict[str, Schema] = {}
        for s in table.values():
            if s.msg_type not in latest or s.version > latest[s.msg_type].version:
                latest[s.msg_type] = s
        self._latest = MappingProxyType(latest)

    def get(self, msg_type: str, version: int) -> Schema | None:
        return self._table.get((msg_type, version))

    def latest(self, msg_type: str) -> Schema:
        try:
            return self._latest[msg_type]
        except KeyError:
            raise SchemaError(f"unknown msg_type {msg_type!r}; known: {sorted(self._latest)}") from None

    @property
    def msg_types(self) -> tuple[str, ...]:
        return tuple(sorted(self._latest))

    def __iter__(self) -> Iterator[Schema]:
        return iter(self._table.values())

    def __len__(self) -> int:
        return len(self._table)

    def with_schema(self, schema: Schema) -> SchemaRegistry:
        """A new registry with ``schema`` added (e.g. a version 2 of a message type)."""
        return SchemaRegistry([*self._table.values(), schema])

    def describe(self) -> str:
        return "\n".join(s.describe() for s in sorted(self, key=lambda s: (s.msg_type, s.version)))


_DEVICES = (DeviceType.operator, DeviceType.haptic, DeviceType.avatar, DeviceType.arm, DeviceType.head)
_I32 = 2**31 - 1


def default_schemas(assist_ranges: AssistRanges | None = None) -> SchemaRegistry:
    """Version-1 schemas of the live plant's messages. Bounds are physical sanity limits of the
    wire (a receiver applies its own, tighter safety limits); assist parameters use the safe ranges
    of ``configs/assist.toml`` (4.4.3). Quaternions are (w, x, y, z), unit norm."""
    ranges = assist_ranges if assist_ranges is not None else AssistRanges.default()
    assist_fields = tuple(
        _real(name, *getattr(ranges, name), unit="-", doc="dynamic nudge parameter (4.3.4)") for name in ASSIST_FIELDS
    )
    return SchemaRegistry(
        [
            Schema(
                "device_status",
                1,
                frozenset(_DEVICES),
                (
                    _choice_set("faults", Fault, len(Fault), doc="active device faults (emergency_stop: its e-stop)"),
                    _choice_set("connected", DeviceType, len(DeviceType), doc="peers this device hears"),
                    _bool("at_origin", doc="device is at its handshake (origin) pose"),
                    _bool("at_home", doc="device is at its home pose"),
                    _int("central_seq_seen", 0, MAX_COUNTER, doc="seq of the last central_state applied (0: none)"),
                ),
                doc="local state, connectivity and faults of a device (3.5.1); device_state is in the envelope",
            ),
            Schema(
                "central_state",
                1,
                frozenset({DeviceType.central}),
                (
                    _int("trial_index", 0, _I32),
                    _choice("task", TaskKind),
                    _int("target_part", -1, 1023, doc="current target part index, -1: none"),
                    _bool("recording", doc="logs are being written"),
                ),
                doc="global supervisor state s_t (3.5.1, eq. 3.8) in the envelope's device_state, plus trial info",
            ),
            Schema(
                "haptic_state",
                1,
                frozenset({DeviceType.haptic}),
                (
                    _vec("handle_position", 3, 2.0, "m", doc="handle position in the device frame"),
                    _vec("handle_orientation", 4, 1.0, "-", unit_norm=True, doc="handle quaternion (w, x, y, z)"),
                    _vec("handle_twist", 6, 20.0, "m/s, rad/s", doc="linear then angular velocity"),
                    _vec("rendered_wrench", 6, 200.0, "N, N m", doc="wrench rendered on the handle"),
                    _real("gripper_command", 0.0, 1.0, "-", doc="0 open .. 1 closed"),
                    _bool("clutch", doc="clutch pressed: robot holds, handle moves freely"),
                ),
                doc="haptic handle state streamed to the avatar as reference (3.1.4)",
            ),
            Schema(
                "avatar_state",
                1,
                frozenset({DeviceType.avatar, DeviceType.arm}),
                (
                    _vec("ee_position", 3, 3.0, "m", doc="end-effector position in {W}"),
                    _vec("ee_orientation", 4, 1.0, "-", unit_norm=True, doc="end-effector quaternion (w, x, y, z)"),
                    _vec("ee_twist", 6, 20.0, "m/s, rad/s"),
                    _vec("contact_wrench", 6, 1000.0, "N, N m", doc="estimated external wrench"),
                    _real("gripper_width", 0.0, 0.2, "m"),
                    _bool("grasped"),
                    _vec("head_pan_tilt", 2, math.pi, "rad"),
                ),
                doc="robot feedback for the haptic device and the central controller (3.1.4)",
            ),
            Schema(
                "assist_params",
                1,
                frozenset({DeviceType.central}),
                (*assist_fields, _int("nudge_id", 0, _I32)),
                doc="dynamic nudge parameters within their safe ranges (4.4.3)",
            ),
            Schema(
                "cues",
                1,
                frozenset({DeviceType.central}),
                (_choice_set("active", Cue, len(Cue)), _int("nudge_id", 0, _I32)),
                doc="active informational cues (4.3.5) for the operator interface",
            ),
            Schema(
                "operator_command",
                1,
                frozenset({DeviceType.operator}),
                (
                    _choice("command", OPERATOR_COMMANDS),
                    _int("command_id", 0, _I32, doc="increments per new command; repeated frames carry the same id"),
                    _choice_set("cues", Cue, len(Cue), doc="cues requested by a 'nudge' command"),
                ),
                doc="operator console command; sent repeatedly (latest wins), de-duplicated by command_id",
            ),
            Schema(
                "operator_input",
                1,
                frozenset({DeviceType.operator}),
                (_vec("head_pan_tilt", 2, math.pi, "rad", doc="operator head (HMD) pan/tilt reference"),),
                doc="operator head pose for the pan-tilt head (3.3.3)",
            ),
        ]
    )


@functools.cache
def _default_registry() -> SchemaRegistry:
    """DEFAULT_SCHEMAS, built on first use (it reads configs/assist.toml)."""
    return default_schemas()


def __getattr__(name: str) -> Any:  # module attribute DEFAULT_SCHEMAS (PEP 562)
    if name == "DEFAULT_SCHEMAS":
        return _default_registry()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _schemas(schemas: SchemaRegistry | None) -> SchemaRegistry:
    return schemas if schemas is not None else _default_registry()


# --------------------------------------------------------------------------------------------
# field validation (shared by outgoing and incoming paths)
# --------------------------------------------------------------------------------------------


class _Reject(Exception):
    def __init__(self, reason: Reason, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


def _tname(v: Any) -> str:
    return type(v).__name__


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


def _check_real(where: str, v: Any, lo: float, hi: float, strict: bool) -> float:
    if strict:
        if type(v) is not float:
            raise _Reject(Reason.wrong_type, f"{where}: expected float, got {_tname(v)}")
    else:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise _Reject(Reason.wrong_type, f"{where}: expected a real number, got {_tname(v)}")
        v = float(v)
    if not math.isfinite(v):
        raise _Reject(Reason.schema_violation, f"{where}: must be finite, got {v!r}")
    if not lo <= v <= hi:
        raise _Reject(Reason.schema_violation, f"{where} = {v!r} is outside [{lo:g}, {hi:g}]")
    return v


def _check_int(where: str, v: Any, lo: float, hi: float, strict: bool) -> int:
    if strict:
        if type(v) is not int:
            raise _Reject(Reason.wrong_type, f"{where}: expected int, got {_tname(v)}")
    else:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
            raise _Reject(Reason.wrong_type, f"{where}: expected an integer, got {_tname(v)}")
        v = int(v)
    if not lo <= v <= hi:
        raise _Reject(Reason.schema_violation, f"{where} = {v} is outside [{int(lo)}, {int(hi)}]")
    return v


def _check_str(where: str, v: Any, strict: bool) -> str:
    if isinstance(v, enum.Enum) and not strict:
        v = v.value
    if type(v) is not str and (strict or not isinstance(v, str)):
        raise _Reject(Reason.wrong_type, f"{where}: expected str, got {_tname(v)}")
    return str(v)


_FLOAT_ONLY = {float}


def _check_real_field(spec: FieldSpec, v: Any, strict: bool) -> float:
    return _check_real(spec.name, v, spec.lo, spec.hi, strict)


def _check_int_field(spec: FieldSpec, v: Any, strict: bool) -> int:
    return _check_int(spec.name, v, spec.lo, spec.hi, strict)


def _check_bool_field(spec: FieldSpec, v: Any, strict: bool) -> bool:
    if type(v) is bool:
        return v
    if not strict and isinstance(v, np.bool_):
        return bool(v)
    raise _Reject(Reason.wrong_type, f"{spec.name}: expected bool, got {_tname(v)}")


def _check_text_field(spec: FieldSpec, v: Any, strict: bool) -> str:
    s = _check_str(spec.name, v, strict)
    if len(s) > spec.length:
        raise _Reject(Reason.schema_violation, f"{spec.name}: {len(s)} chars > {spec.length}")
    return s


def _check_choice_field(spec: FieldSpec, v: Any, strict: bool) -> str:
    s = _check_str(spec.name, v, strict)
    if s not in spec.choices:
        raise _Reject(Reason.schema_violation, f"{spec.name} = {_short(s)} is not one of {list(spec.choices)}")
    return s


def _check_norm(spec: FieldSpec, out: tuple[float, ...]) -> tuple[float, ...]:
    if spec.unit_norm:
        norm = math.sqrt(math.fsum(x * x for x in out))
        if abs(norm - 1.0) > UNIT_NORM_TOL:
            raise _Reject(Reason.schema_violation, f"{spec.name}: norm {norm:.6g} is not 1 (tol {UNIT_NORM_TOL:g})")
    return out


def _check_vector_field(spec: FieldSpec, v: Any, strict: bool) -> tuple[float, ...]:
    where = spec.name
    if type(v) is list and len(v) == spec.length:
        # fast path for the common valid case: a NaN or an infinity makes the sum non-finite,
        # and the bounds are finite
        if set(map(type, v)) == _FLOAT_ONLY and math.isfinite(sum(v)) and spec.lo <= min(v) and max(v) <= spec.hi:
            return _check_norm(spec, tuple(v))
    if type(v) is list:
        items = v
    elif not strict and isinstance(v, (tuple, list, np.ndarray)):
        if isinstance(v, np.ndarray) and v.ndim != 1:
            raise _Reject(Reason.schema_violation, f"{where}: expected shape ({spec.length},), got {v.shape}")
        items = list(v)
    else:
        raise _Reject(Reason.wrong_type, f"{where}: expected a list of {spec.length} floats, got {_tname(v)}")
    if len(items) != spec.length:
        raise _Reject(Reason.schema_violation, f"{where}: expected {spec.length} values, got {len(items)}")
    out = tuple(_check_real(f"{where}[{i}]", x, spec.lo, spec.hi, strict) for i, x in enumerate(items))
    return _check_norm(spec, out)


def _check_choice_set_field(spec: FieldSpec, v: Any, strict: bool) -> tuple[str, ...]:
    where = spec.name
    if type(v) is list:
        items = v
    elif not strict and isinstance(v, (tuple, list, set, frozenset)):
        items = sorted(v, key=lambda c: str(getattr(c, "value", c))) if isinstance(v, (set, frozenset)) else list(v)
    else:
        raise _Reject(Reason.wrong_type, f"{where}: expected a list of str, got {_tname(v)}")
    if len(items) > spec.length:
        raise _Reject(Reason.schema_violation, f"{where}: {len(items)} items > {spec.length}")
    out = tuple(_check_str(f"{where}[{i}]", x, strict) for i, x in enumerate(items))
    for s in out:
        if s not in spec.choices:
            raise _Reject(Reason.schema_violation, f"{where}: {_short(s)} is not one of {list(spec.choices)}")
    if len(set(out)) != len(out):
        raise _Reject(Reason.schema_violation, f"{where}: items must be distinct")
    return out


_CHECKERS: dict[FieldKind, Callable[[FieldSpec, Any, bool], Any]] = {
    FieldKind.real: _check_real_field,
    FieldKind.integer: _check_int_field,
    FieldKind.boolean: _check_bool_field,
    FieldKind.text: _check_text_field,
    FieldKind.choice: _check_choice_field,
    FieldKind.vector: _check_vector_field,
    FieldKind.choice_set: _check_choice_set_field,
}


def _check_field(spec: FieldSpec, v: Any, strict: bool) -> Any:
    return _CHECKERS[spec.kind](spec, v, strict)


def _check_payload(schema: Schema, payload: Any, strict: bool) -> dict[str, Any]:
    if strict:
        if type(payload) is not dict:
            raise _Reject(Reason.wrong_type, f"payload: expected a map, got {_tname(payload)}")
    elif not isinstance(payload, Mapping):
        raise _Reject(Reason.wrong_type, f"payload: expected a mapping, got {_tname(payload)}")
    names = schema.field_names
    if payload.keys() != names:
        extra = sorted(_short(k) for k in payload if k not in names)
        missing = sorted(n for n in names if n not in payload)
        raise _Reject(
            Reason.schema_violation,
            f"{schema.msg_type} v{schema.version} payload: missing {missing}, unexpected {extra}",
        )
    return {name: check(f, payload[name], strict) for name, f, check in schema._checks}  # type: ignore[attr-defined]


# --------------------------------------------------------------------------------------------
# messages
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Message:
    """What a device publishes: the shared message structure of 3.1.2.

    ``timestamp`` is the sample time in seconds on the publisher's clock (by convention
    ``time.time()``); ``payload`` must satisfy the schema of (``msg_type``, ``version``).
    Vectors arrive as tuples of floats, enumerations as plain strings.
    """

    msg_type: str
    device_type: DeviceType
    device_state: DeviceState
    timestamp: float
    payload: Mapping[str, Any]
    version: int = 1

    def __post_init__(self) -> None:
        if type(self.device_type) is not DeviceType:
            try:
                object.__setattr__(self, "device_type", DeviceType(self.device_type))
            except ValueError:
                raise ParameterError(
                    f"message.device_type = {self.device_type!r} is not one of {[d.value for d in DeviceType]}"
                ) from None
        if type(self.device_state) is not DeviceState:
            try:
                object.__setattr__(self, "device_state", DeviceState(self.device_state))
            except ValueError:
                raise ParameterError(
                    f"message.device_state = {self.device_state!r} is not one of {[s.value for s in DeviceState]}"
                ) from None
        if type(self.timestamp) is not float or not math.isfinite(self.timestamp):
            require_finite("message.timestamp", self.timestamp)
            object.__setattr__(self, "timestamp", float(self.timestamp))
        if not isinstance(self.payload, MappingProxyType):
            if not isinstance(self.payload, Mapping):
                raise ParameterError(f"message.payload must be a mapping, got {_tname(self.payload)}")
            object.__setattr__(self, "payload", MappingProxyType(dict(self.payload)))


@dataclasses.dataclass(frozen=True)
class Frame:
    """A message as it travels: stamped by its sender with session, sequence number and the
    sender's wall-clock send time ``sent_at`` [s since the epoch]."""

    sender: str
    session: int
    seq: int
    sent_at: float
    message: Message


@dataclasses.dataclass(frozen=True)
class Received:
    """An accepted frame, with the receiver's monotonic arrival time [s] and source address."""

    frame: Frame
    received_at: float
    source: tuple[str, int] | None = None

    @property
    def message(self) -> Message:
        return self.frame.message

    @property
    def payload(self) -> Mapping[str, Any]:
        return self.frame.message.payload

    @property
    def sender(self) -> str:
        return self.frame.sender

    @property
    def seq(self) -> int:
        return self.frame.seq

    @property
    def session(self) -> int:
        return self.frame.session

    @property
    def msg_type(self) -> str:
        return self.frame.message.msg_type

    @property
    def device_state(self) -> DeviceState:
        return self.frame.message.device_state


@dataclasses.dataclass(frozen=True)
class Rejection:
    """A refused datagram: the counter it increments and a human-readable detail."""

    reason: Reason
    detail: str = ""
    sender: str | None = None


def validate_message(message: Message, schemas: SchemaRegistry | None = None) -> Message:
    """Check an outgoing message against its schema; return it with a normalised payload
    (numpy arrays -> tuples of float, enum members -> str). Raises :class:`SchemaError` naming
    the field."""
    reg = _schemas(schemas)
    schema = reg.get(message.msg_type, message.version)
    if schema is None:
        raise SchemaError(
            f"no schema for msg_type {message.msg_type!r} version {message.version}; known: "
            f"{sorted(f'{s.msg_type} v{s.version}' for s in reg)}"
        )
    if message.device_type not in schema.senders:
        raise SchemaError(
            f"{message.msg_type}: device type {message.device_type.value!r} may not send it; "
            f"allowed senders: {sorted(s.value for s in schema.senders)}"
        )
    try:
        payload = _check_payload(schema, message.payload, strict=False)
    except _Reject as exc:
        raise SchemaError(f"{message.msg_type} v{message.version}: {exc.detail}") from None
    return dataclasses.replace(message, payload=MappingProxyType(payload))


def _check_name(field: str, name: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ParameterError(f"{field} = {name!r} must match {_NAME_RE.pattern}")
    return name


# --------------------------------------------------------------------------------------------
# codec
# --------------------------------------------------------------------------------------------


def _seal(body: bytes, key: bytes | None) -> bytes:
    if len(body) > 0xFFFF:
        raise SchemaError(f"frame body is {len(body)} bytes; the wire format allows at most 65535")
    flags = FLAG_MAC if key is not None else 0
    data = _HEADER.pack(MAGIC, WIRE_VERSION, flags, len(body)) + body
    if key is not None:
        data += hmac.digest(key, data, "sha256")
    return data


def sign_body(body: bytes, key: bytes | None) -> bytes:
    """Wrap raw body bytes in a header and (if ``key``) an HMAC tag — a correctly *signed*
    datagram whatever the body holds. Used by the fuzzers to reach the parser past the MAC."""
    return _seal(body, key)


def encode(
    frame: Frame,
    key: bytes | None,
    *,
    schemas: SchemaRegistry | None = None,
    max_packet_bytes: int = MAX_DATAGRAM,
    validate: bool = True,
) -> bytes:
    """Serialise ``frame`` to one datagram; ``key`` None sends it unauthenticated.

    With ``validate`` the message is checked against its schema and the envelope values against
    their ranges first (:class:`SchemaError` / :class:`ParameterError` naming the field), so a
    device can never put a NaN or an unknown state on the wire.
    """
    msg = frame.message
    if validate:
        msg = validate_message(msg, schemas)
        _check_name("frame.sender", frame.sender)
        for name, v in (("frame.session", frame.session), ("frame.seq", frame.seq)):
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_COUNTER:
                raise ParameterError(f"{name} = {v!r} must be an integer in [1, 2**63 - 1]")
        require_positive("frame.sent_at", frame.sent_at)
    body = msgpack.packb(
        [
            msg.msg_type,
            msg.version,
            frame.sender,
            frame.session,
            frame.seq,
            float(frame.sent_at),
            msg.device_type.value,
            msg.device_state.value,
            float(msg.timestamp),
            dict(msg.payload),
        ],
        use_bin_type=True,
    )
    data = _seal(body, key)
    if len(data) > max_packet_bytes:
        raise SchemaError(f"encoded {msg.msg_type} frame is {len(data)} bytes > max_packet_bytes = {max_packet_bytes}")
    return data


@dataclasses.dataclass(frozen=True)
class PeerSpec:
    """An allow-listed peer: its endpoint name, device type and UDP address."""

    name: str
    device_type: DeviceType
    host: str = "127.0.0.1"
    port: int = 0

    def __post_init__(self) -> None:
        _check_name("peer.name", self.name)
        try:
            object.__setattr__(self, "device_type", DeviceType(self.device_type))
        except ValueError:
            raise ParameterError(
                f"peer {self.name}: device_type {self.device_type!r} is not one of {[d.value for d in DeviceType]}"
            ) from None
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise ParameterError(f"peer {self.name}: port = {self.port!r} must be in [1, 65535]")


def _resolve_ipv4(host: str, field: str) -> str:
    try:
        infos = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise ConfigError(f"{field} = {host!r} does not resolve to an IPv4 address: {exc}") from None
    return str(infos[0][4][0])


@dataclasses.dataclass(frozen=True)
class ReceiverPolicy:
    """What a receiver accepts: allow-listed peers, schemas, authentication and limits.

    ``auth_required`` True means every datagram must carry a valid HMAC-SHA256 tag.
    ``max_clock_skew_s`` bounds |sent_at - receiver wall clock| [s]; 0 disables the check.
    ``watchdog_s`` is the default silence [s] after which :meth:`ReceiverState.peer_alive`
    reports a peer gone.
    """

    peers: Mapping[str, PeerSpec]
    schemas: SchemaRegistry
    auth_required: bool = True
    max_packet_bytes: int = 1400
    max_clock_skew_s: float = 2.0
    check_source_address: bool = True
    replay_window: int = 64
    watchdog_s: float = 0.1

    def __post_init__(self) -> None:
        peers = dict(self.peers)
        for name, p in peers.items():
            if not isinstance(p, PeerSpec) or p.name != name:
                raise ParameterError(f"policy.peers[{name!r}] must be a PeerSpec named {name!r}")
        object.__setattr__(self, "peers", MappingProxyType(peers))
        addresses = {
            name: (_resolve_ipv4(p.host, f"peer {name}.host"), p.port) for name, p in peers.items()
        }
        object.__setattr__(self, "_addresses", MappingProxyType(addresses))
        if isinstance(self.max_packet_bytes, bool) or not HEADER_SIZE + TAG_SIZE < self.max_packet_bytes <= MAX_DATAGRAM:
            raise ParameterError(
                f"policy.max_packet_bytes = {self.max_packet_bytes!r} must be in [{HEADER_SIZE + TAG_SIZE + 1}, {MAX_DATAGRAM}]"
            )
        require_nonnegative("policy.max_clock_skew_s", self.max_clock_skew_s)
        if isinstance(self.replay_window, bool) or not 1 <= self.replay_window <= 4096:
            raise ParameterError(f"policy.replay_window = {self.replay_window!r} must be in [1, 4096]")
        require_positive("policy.watchdog_s", self.watchdog_s)

    def address_of(self, peer: str) -> tuple[str, int]:
        return self._addresses[peer]  # type: ignore[attr-defined]


def parse(
    data: bytes,
    key: bytes | None,
    policy: ReceiverPolicy,
    *,
    wall: float | None = None,
    source: tuple[str, int] | None = None,
) -> Frame | Rejection:
    """Check one datagram against ``policy`` and return its :class:`Frame` or a :class:`Rejection`.

    Pure: no state, no clock, no sockets. ``wall`` is the receiver's wall clock [s since the
    epoch] for the skew check (None skips it); ``source`` the (ip, port) it came from (None skips
    the address check). Never raises on any input bytes.
    """
    n = len(data)
    if n > policy.max_packet_bytes:
        return Rejection(Reason.oversized, f"{n} bytes > max_packet_bytes {policy.max_packet_bytes}")
    if n < HEADER_SIZE:
        return Rejection(Reason.truncated, f"{n} bytes < header {HEADER_SIZE}")
    magic, version, flags, body_len = _HEADER.unpack_from(data)
    if magic != MAGIC:
        return Rejection(Reason.malformed, "bad magic")
    if version != WIRE_VERSION:
        return Rejection(Reason.malformed, f"wire version {version} != {WIRE_VERSION}")
    if flags & ~FLAG_MAC:
        return Rejection(Reason.malformed, f"unknown flag bits 0x{flags:02x}")
    has_mac = bool(flags & FLAG_MAC)
    if policy.auth_required and not has_mac:
        return Rejection(Reason.unauthenticated, "no MAC; authentication is required")
    expected = HEADER_SIZE + body_len + (TAG_SIZE if has_mac else 0)
    if n < expected:
        return Rejection(Reason.truncated, f"{n} bytes < {expected} declared by the header")
    if n > expected:
        return Rejection(Reason.malformed, f"{n - expected} trailing bytes")
    if policy.auth_required:
        if key is None:
            return Rejection(Reason.bad_mac, "no key configured")
        mv = memoryview(data)
        tag = hmac.digest(key, mv[: n - TAG_SIZE], "sha256")
        if not hmac.compare_digest(tag, mv[n - TAG_SIZE :]):
            return Rejection(Reason.bad_mac, "MAC does not verify")
    body = data[HEADER_SIZE : HEADER_SIZE + body_len]
    try:
        obj = msgpack.unpackb(body, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises ValueError subclasses and, on odd input, others
        return Rejection(Reason.malformed, f"invalid MsgPack: {type(exc).__name__}")
    try:
        return _frame_from(obj, policy, wall, source)
    except _Reject as exc:
        return Rejection(exc.reason, exc.detail)


_DEVICE_TYPES = {d.value: d for d in DeviceType}
_ENVELOPE_TYPES = tuple(tp for _, tp in ENVELOPE_FIELDS)
_DEVICE_STATES = {d.value: d for d in DeviceState}


def _frame_from(obj: Any, policy: ReceiverPolicy, wall: float | None, source: tuple[str, int] | None) -> Frame:
    if type(obj) is not list:
        raise _Reject(Reason.wrong_type, f"envelope: expected an array, got {_tname(obj)}")
    if len(obj) != len(ENVELOPE_FIELDS):
        raise _Reject(Reason.schema_violation, f"envelope has {len(obj)} fields, expected {len(ENVELOPE_FIELDS)}")
    if tuple(map(type, obj)) != _ENVELOPE_TYPES:
        for (name, tp), v in zip(ENVELOPE_FIELDS, obj):
            if type(v) is not tp:
                raise _Reject(Reason.wrong_type, f"envelope.{name}: expected {tp.__name__}, got {_tname(v)}")
    msg_type, version, sender, session, seq, sent_at, device_type, device_state, timestamp, payload = obj
    schema = policy.schemas.get(msg_type, version)
    if schema is None:
        raise _Reject(Reason.schema_violation, f"no schema for {_short(msg_type)} v{version}")
    if not 1 <= session <= MAX_COUNTER:
        raise _Reject(Reason.schema_violation, f"envelope.session = {session} outside [1, 2**63-1]")
    if not 1 <= seq <= MAX_COUNTER:
        raise _Reject(Reason.schema_violation, f"envelope.seq = {seq} outside [1, 2**63-1]")
    if not (math.isfinite(sent_at) and sent_at > 0.0):
        raise _Reject(Reason.schema_violation, f"envelope.sent_at = {sent_at!r} must be finite and > 0")
    if not math.isfinite(timestamp):
        raise _Reject(Reason.schema_violation, f"envelope.timestamp = {timestamp!r} must be finite")
    dtype = _DEVICE_TYPES.get(device_type)
    if dtype is None:
        raise _Reject(Reason.schema_violation, f"envelope.device_type = {_short(device_type)} unknown")
    dstate = _DEVICE_STATES.get(device_state)
    if dstate is None:
        raise _Reject(Reason.schema_violation, f"envelope.device_state = {_short(device_state)} unknown")
    peer = policy.peers.get(sender)
    if peer is None:
        raise _Reject(Reason.unknown_peer, f"sender {_short(sender)} is not on the allow-list")
    if peer.device_type is not dtype:
        raise _Reject(Reason.unknown_peer, f"sender {sender} claims device type {dtype.value}, allow-list says {peer.device_type.value}")
    if source is not None and policy.check_source_address and tuple(source[:2]) != policy.address_of(sender):
        raise _Reject(Reason.unknown_peer, f"sender {sender} from {source[0]}:{source[1]}, expected {policy.address_of(sender)}")
    if dtype not in schema.senders:
        raise _Reject(Reason.schema_violation, f"{msg_type} may not be sent by a {dtype.value}")
    if wall is not None and policy.max_clock_skew_s > 0.0 and abs(sent_at - wall) > policy.max_clock_skew_s:
        raise _Reject(Reason.clock_skew, f"sent_at is {sent_at - wall:+.3f} s from our clock (max {policy.max_clock_skew_s:g})")
    checked = _check_payload(schema, payload, strict=True)
    message = Message(msg_type, dtype, dstate, timestamp, MappingProxyType(checked), version)
    return Frame(sender, session, seq, sent_at, message)


# --------------------------------------------------------------------------------------------
# admission: replay window, latest-packet-wins, monitoring
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PeerStatus:
    """Snapshot of one peer's link, for state machines, status lines and logs.

    Times are on the receiver's monotonic clock [s]; ``loss_fraction`` is 1 - (distinct
    sequence numbers received) / (span from the first to the highest one) in the current
    session; ``recent_loss_fraction`` the same over the last ``replay_window`` numbers (late
    packets still in flight count as lost until they arrive)."""

    name: str
    alive: bool
    heard: bool
    last_seen: float | None
    silence_s: float | None
    rate_hz: float
    loss_fraction: float
    recent_loss_fraction: float
    session: int | None
    restarts: int
    accepted: int
    replayed: int
    out_of_order: int
    highest_seq: int


class _Track:
    """Per-peer receive state (mutated by the receive path only)."""

    __slots__ = (
        "session", "highest", "bitmap", "first_seq", "unique", "latest_seq", "first_seen",
        "last_seen", "ewma_dt", "accepted", "replayed", "out_of_order", "restarts",
    )

    def __init__(self, session: int, seq: int, now: float) -> None:
        self.session = session
        self.highest = seq - 1
        self.bitmap = 0
        self.first_seq = seq
        self.unique = 0
        self.latest_seq: dict[str, int] = {}
        self.first_seen = now
        self.last_seen: float | None = None
        self.ewma_dt = 0.0
        self.accepted = 0
        self.replayed = 0
        self.out_of_order = 0
        self.restarts = 0


#: smoothing of the inter-arrival time for rate_hz (about 50 packets of memory)
_RATE_ALPHA = 0.02


class ReceiverState:
    """Mutable receive-side state of one endpoint: replay windows, latest accepted message per
    (peer, msg_type), rejection counters and per-peer monitoring. Not thread-safe by itself; the
    :class:`Endpoint` guards it with its lock."""

    def __init__(self, policy: ReceiverPolicy) -> None:
        self.policy = policy
        self._tracks: dict[str, _Track] = {}
        self._latest: dict[tuple[str, str], Received] = {}
        self.rejections: dict[Reason, int] = {r: 0 for r in Reason}
        self.accepted = 0
        self._mask = (1 << policy.replay_window) - 1

    # ---- counting
    def reject(self, rejection: Rejection) -> Rejection:
        self.rejections[rejection.reason] += 1
        return rejection

    def counters(self) -> dict[str, int]:
        out = {r.value: c for r, c in self.rejections.items()}
        out["accepted"] = self.accepted
        out["rejected"] = sum(self.rejections.values())
        return out

    # ---- admission
    def admit(self, frame: Frame, now: float, source: tuple[str, int] | None = None) -> Received | Rejection:
        """Apply replay and latest-packet-wins rules to a parsed frame; store and count it."""
        tr = self._tracks.get(frame.sender)
        if tr is None or frame.session > tr.session:
            restarts = 0 if tr is None else tr.restarts + 1
            if tr is not None:
                log.info("peer %s restarted (session %d -> %d)", frame.sender, tr.session, frame.session)
                for key in [k for k in self._latest if k[0] == frame.sender]:
                    del self._latest[key]
            tr = _Track(frame.session, frame.seq, now)
            tr.restarts = restarts
            self._tracks[frame.sender] = tr
        elif frame.session < tr.session:
            tr.replayed += 1
            return self.reject(Rejection(Reason.replay, f"old session {frame.session} < {tr.session}", frame.sender))
        seq = frame.seq
        window = self.policy.replay_window
        if seq > tr.highest:
            shift = seq - tr.highest
            tr.bitmap = ((tr.bitmap << shift) | 1) & self._mask if shift < window else 1
            tr.highest = seq
        else:
            back = tr.highest - seq
            if back >= window:
                tr.replayed += 1
                return self.reject(Rejection(Reason.replay, f"seq {seq} older than the replay window", frame.sender))
            bit = 1 << back
            if tr.bitmap & bit:
                tr.replayed += 1
                return self.reject(Rejection(Reason.replay, f"seq {seq} already received", frame.sender))
            tr.bitmap |= bit
        tr.unique += 1
        msg_type = frame.message.msg_type
        if seq <= tr.latest_seq.get(msg_type, 0):
            tr.out_of_order += 1
            return self.reject(
                Rejection(Reason.out_of_order, f"seq {seq} older than latest {msg_type} {tr.latest_seq[msg_type]}", frame.sender)
            )
        tr.latest_seq[msg_type] = seq
        if tr.last_seen is not None:
            dt = max(0.0, now - tr.last_seen)
            tr.ewma_dt = dt if tr.ewma_dt == 0.0 else tr.ewma_dt + _RATE_ALPHA * (dt - tr.ewma_dt)
        tr.last_seen = now
        tr.accepted += 1
        self.accepted += 1
        rec = Received(frame, now, source)
        self._latest[(frame.sender, msg_type)] = rec
        return rec

    # ---- queries
    def _known(self, peer: str) -> None:
        if peer not in self.policy.peers:
            raise KeyError(f"{peer!r} is not an allow-listed peer; peers: {sorted(self.policy.peers)}")

    def latest(self, peer: str, msg_type: str) -> Received | None:
        """Latest accepted message of ``msg_type`` from ``peer`` (None before the first)."""
        self._known(peer)
        return self._latest.get((peer, msg_type))

    def peer_alive(self, peer: str, now: float, timeout: float | None = None) -> bool:
        """True if ``peer`` had a frame accepted within ``timeout`` [s] (default: the policy's
        watchdog) before ``now`` (receiver monotonic clock). False before the first frame."""
        self._known(peer)
        tr = self._tracks.get(peer)
        if tr is None or tr.last_seen is None:
            return False
        limit = self.policy.watchdog_s if timeout is None else timeout
        return now - tr.last_seen <= limit

    def peer_status(self, peer: str, now: float) -> PeerStatus:
        self._known(peer)
        tr = self._tracks.get(peer)
        if tr is None:
            return PeerStatus(peer, False, False, None, None, 0.0, 0.0, 0.0, None, 0, 0, 0, 0, 0)
        span = tr.highest - tr.first_seq + 1
        loss = 1.0 - tr.unique / span if span > 0 else 0.0
        recent_span = min(self.policy.replay_window, span)
        recent = 1.0 - (tr.bitmap & ((1 << recent_span) - 1)).bit_count() / recent_span if recent_span > 0 else 0.0
        return PeerStatus(
            name=peer,
            alive=self.peer_alive(peer, now),
            heard=tr.last_seen is not None,
            last_seen=tr.last_seen,
            silence_s=None if tr.last_seen is None else now - tr.last_seen,
            rate_hz=1.0 / tr.ewma_dt if tr.ewma_dt > 0.0 else 0.0,
            loss_fraction=max(0.0, loss),
            recent_loss_fraction=max(0.0, recent),
            session=tr.session,
            restarts=tr.restarts,
            accepted=tr.accepted,
            replayed=tr.replayed,
            out_of_order=tr.out_of_order,
            highest_seq=tr.highest,
        )


def decode(
    data: bytes,
    key: bytes | None,
    state: ReceiverState,
    now: float,
    *,
    wall: float | None = None,
    source: tuple[str, int] | None = None,
) -> Received | Rejection:
    """Receiver core: :func:`parse` then :meth:`ReceiverState.admit`, counting every outcome.

    ``now`` is the receiver's monotonic clock [s] (monitoring); ``wall`` its wall clock for the
    skew check (defaults to ``now``, for simulated clocks). No sockets, no threads; never raises
    on any input bytes.
    """
    result = parse(data, key, state.policy, wall=now if wall is None else wall, source=source)
    if isinstance(result, Rejection):
        return state.reject(result)
    return state.admit(result, now, source)


# --------------------------------------------------------------------------------------------
# configuration and key files
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AuthSettings:
    """HMAC-SHA256 authentication. ``enabled`` is True unless set to false explicitly."""

    enabled: bool = True
    key_file: str = "~/.config/teleonudge/comms.key"
    min_key_bytes: int = 32

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ParameterError(f"auth.enabled = {self.enabled!r} must be true or false")
        if isinstance(self.min_key_bytes, bool) or not isinstance(self.min_key_bytes, int) or not 32 <= self.min_key_bytes <= 4096:
            raise ParameterError(f"auth.min_key_bytes = {self.min_key_bytes!r} must be in [32, 4096]")


@dataclasses.dataclass(frozen=True)
class LinkSettings:
    """Rates, timeouts and limits of one endpoint's link (units in the names)."""

    send_rate_hz: float = 800.0  # fixed send-thread rate [Hz] (3.1.1: up to 800 Hz)
    publish_timeout_s: float = 0.25  # a message not re-published within this is no longer sent [s]
    watchdog_s: float = 0.1  # a peer silent for longer is not alive [s]
    max_packet_bytes: int = 1400  # datagram limit [bytes]; < Ethernet MTU, no IP fragmentation
    replay_window: int = 64  # sequence numbers remembered per peer
    max_clock_skew_s: float = 2.0  # |sent_at - our wall clock| bound [s]; 0 disables
    receive_buffer_bytes: int = 1 << 20  # SO_RCVBUF request [bytes]
    check_source_address: bool = True  # source (ip, port) must match the allow-list entry

    def __post_init__(self) -> None:
        require_range("link.send_rate_hz", require_finite("link.send_rate_hz", self.send_rate_hz), 0.0, 1000.0, lo_open=True)
        require_positive("link.publish_timeout_s", self.publish_timeout_s)
        require_positive("link.watchdog_s", self.watchdog_s)
        require_range("link.max_packet_bytes", self.max_packet_bytes, HEADER_SIZE + TAG_SIZE + 1, MAX_DATAGRAM)
        require_range("link.replay_window", self.replay_window, 1, 4096)
        require_nonnegative("link.max_clock_skew_s", self.max_clock_skew_s)
        require_range("link.receive_buffer_bytes", self.receive_buffer_bytes, 4096, 1 << 28)


@dataclasses.dataclass(frozen=True)
class EndpointEntry:
    """One endpoint in configs/plant/comms.toml; unset overrides take the [link] values."""

    device_type: DeviceType
    port: int
    peers: tuple[str, ...]
    host: str = "127.0.0.1"
    send_rate_hz: float | None = None
    watchdog_s: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.port, bool) or not 1024 <= self.port <= 65535:
            raise ParameterError(f"port = {self.port!r} must be in [1024, 65535]")
        for p in self.peers:
            _check_name("peers[]", p)
        if len(set(self.peers)) != len(self.peers):
            raise ParameterError(f"peers {list(self.peers)} lists a peer twice")


@dataclasses.dataclass(frozen=True)
class CommsFile:
    """The whole communication topology (configs/plant/comms.toml)."""

    endpoints: Mapping[str, EndpointEntry]
    auth: AuthSettings = dataclasses.field(default_factory=AuthSettings)
    link: LinkSettings = dataclasses.field(default_factory=LinkSettings)

    def __post_init__(self) -> None:
        eps = dict(self.endpoints)
        addresses: dict[tuple[str, int], str] = {}
        for name, e in eps.items():
            _check_name("endpoint name", name)
            if name in e.peers:
                raise ConfigError(f"endpoints.{name}.peers lists the endpoint itself")
            for p in e.peers:
                if p not in eps:
                    raise ConfigError(f"endpoints.{name}.peers: {p!r} is not an endpoint; endpoints: {sorted(eps)}")
                if name not in eps[p].peers:
                    raise ConfigError(f"endpoints.{name}.peers lists {p!r}, but endpoints.{p}.peers does not list {name!r}")
            addr = (e.host, e.port)
            if addr in addresses:
                raise ConfigError(f"endpoints.{name} and endpoints.{addresses[addr]} both use {e.host}:{e.port}")
            addresses[addr] = name
        object.__setattr__(self, "endpoints", MappingProxyType(eps))


@dataclasses.dataclass(frozen=True)
class EndpointConfig:
    """Everything one endpoint needs: its identity and address, its allow-listed peers (which are
    also where it sends), its link settings and authentication."""

    name: str
    device_type: DeviceType
    peers: tuple[PeerSpec, ...]
    host: str = "127.0.0.1"
    port: int = 0  # 0: an ephemeral port (tests); a real deployment uses the file's ports
    link: LinkSettings = dataclasses.field(default_factory=LinkSettings)
    auth: AuthSettings = dataclasses.field(default_factory=AuthSettings)

    def __post_init__(self) -> None:
        _check_name("endpoint.name", self.name)
        try:
            object.__setattr__(self, "device_type", DeviceType(self.device_type))
        except ValueError:
            raise ParameterError(
                f"endpoint {self.name}: device_type {self.device_type!r} is not one of {[d.value for d in DeviceType]}"
            ) from None
        if isinstance(self.port, bool) or not 0 <= self.port <= 65535:
            raise ParameterError(f"endpoint.port = {self.port!r} must be in [0, 65535]")
        names = [p.name for p in self.peers]
        if len(set(names)) != len(names) or self.name in names:
            raise ParameterError(f"endpoint {self.name}: peers {names} must be distinct and exclude itself")
        object.__setattr__(self, "peers", tuple(self.peers))

    def policy(self, schemas: SchemaRegistry | None = None) -> ReceiverPolicy:
        return ReceiverPolicy(
            peers={p.name: p for p in self.peers},
            schemas=_schemas(schemas),
            auth_required=self.auth.enabled,
            max_packet_bytes=self.link.max_packet_bytes,
            max_clock_skew_s=self.link.max_clock_skew_s,
            check_source_address=self.link.check_source_address,
            replay_window=self.link.replay_window,
            watchdog_s=self.link.watchdog_s,
        )


def load_comms_file(source: str | Path = "plant/comms") -> CommsFile:
    """Read the topology file (packaged ``plant/comms`` or a path) into a :class:`CommsFile`."""
    if isinstance(source, str) and not Path(source).is_file() and not source.endswith(".toml"):
        data = load_toml(packaged_config_path(source))
    else:
        data = load_toml(source)
    return build(CommsFile, data, str(source))


def load_endpoint_config(name: str, source: str | Path = "plant/comms") -> EndpointConfig:
    """The :class:`EndpointConfig` of endpoint ``name`` in the topology file ``source``."""
    f = load_comms_file(source)
    if name not in f.endpoints:
        raise ConfigError(f"{source}: no endpoint named {name!r}; endpoints: {sorted(f.endpoints)}")
    e = f.endpoints[name]
    link = dataclasses.replace(
        f.link,
        **{k: getattr(e, k) for k in ("send_rate_hz", "watchdog_s") if getattr(e, k) is not None},
    )
    peers = tuple(
        PeerSpec(p, f.endpoints[p].device_type, f.endpoints[p].host, f.endpoints[p].port) for p in e.peers
    )
    return EndpointConfig(name, e.device_type, peers, e.host, e.port, link, f.auth)


class KeyFileError(ConfigError):
    """The authentication key file is missing, too short, malformed or not private."""


_KEY_HELP = (
    "create one with `python -m teleonudge.plant.comms keygen {path}` (or "
    "teleonudge.plant.comms.write_key_file), copy it to every machine of the setup, or set "
    "auth.enabled = false explicitly to run unauthenticated"
)


def load_key(path: str | Path, min_bytes: int = 32) -> bytes:
    """Read a shared HMAC key: hex text (whitespace ignored) of at least ``min_bytes`` bytes, in a
    regular file readable by its owner only. Raises :class:`KeyFileError` saying what is wrong and
    how to fix it."""
    p = Path(path).expanduser()
    try:
        st = p.stat()
    except FileNotFoundError:
        raise KeyFileError(f"comms key file {str(p)!r} does not exist; " + _KEY_HELP.format(path=p)) from None
    except OSError as exc:
        raise KeyFileError(f"comms key file {str(p)!r} cannot be read: {exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"comms key file {str(p)!r} is not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(
            f"comms key file {str(p)!r} has mode {stat.S_IMODE(st.st_mode):04o}: it must be private to its "
            f"owner (run `chmod 600 {p}`)"
        )
    try:
        text = p.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"comms key file {str(p)!r} must hold hex text: {exc}") from None
    compact = "".join(text.split())
    try:
        key = bytes.fromhex(compact)
    except ValueError:
        raise KeyFileError(f"comms key file {str(p)!r} must hold the key as hex digits only") from None
    if len(key) < min_bytes:
        raise KeyFileError(
            f"comms key file {str(p)!r} holds a {len(key)}-byte key; at least {min_bytes} bytes are required "
            "(" + _KEY_HELP.format(path=p) + ")"
        )
    return key


def write_key_file(path: str | Path, nbytes: int = 32, *, overwrite: bool = False) -> Path:
    """Create a new random key file (hex, mode 0600; parent directories 0700). Refuses to
    overwrite an existing file unless ``overwrite``."""
    if isinstance(nbytes, bool) or not isinstance(nbytes, int) or not 32 <= nbytes <= 4096:
        raise ParameterError(f"nbytes = {nbytes!r} must be in [32, 4096]")
    p = Path(path).expanduser()
    p.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{str(p)!r} exists; pass overwrite=True to replace it") from None
    with os.fdopen(fd, "w", encoding="ascii") as fh:
        fh.write(secrets.token_hex(nbytes) + "\n")
    os.chmod(p, 0o600)
    return p


# --------------------------------------------------------------------------------------------
# transports
# --------------------------------------------------------------------------------------------


class Transport(Protocol):
    """A datagram carrier. ``recv`` waits at most its poll interval and returns None on timeout;
    ``poll(now)`` lets wrappers release delayed datagrams (called by the send thread each tick)."""

    @property
    def address(self) -> tuple[str, int]: ...

    def send(self, data: bytes, address: tuple[str, int]) -> None: ...

    def recv(self) -> tuple[bytes, tuple[str, int]] | None: ...

    def poll(self, now: float) -> None: ...

    def close(self) -> None: ...


class UdpTransport:
    """A UDP socket bound to ``host:port`` (loopback by default; port 0 picks a free one)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        poll_s: float = 0.01,
        receive_buffer_bytes: int = 1 << 20,
    ) -> None:
        require_positive("poll_s", poll_s)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(receive_buffer_bytes))
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise ConfigError(f"cannot bind UDP socket to {host}:{port}: {exc}") from None
        self._sock.settimeout(poll_s)
        self._buf = bytearray(65536)
        self._view = memoryview(self._buf)
        self._closed = False
        if not host.startswith("127.") and host != "localhost":
            log.warning("comms socket bound to non-loopback address %s:%d", host, port)

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._sock.getsockname()[:2]
        return (str(host), int(port))

    def send(self, data: bytes, address: tuple[str, int]) -> None:
        self._sock.sendto(data, address)

    def recv(self) -> tuple[bytes, tuple[str, int]] | None:
        try:
            n, addr = self._sock.recvfrom_into(self._buf)
        except (TimeoutError, BlockingIOError):
            return None
        return bytes(self._view[:n]), (str(addr[0]), int(addr[1]))

    def poll(self, now: float) -> None:
        return None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._sock.close()


@dataclasses.dataclass(frozen=True)
class FaultConfig:
    """Network faults to inject (probabilities per datagram, times in s).

    A datagram is dropped with probability ``loss``; otherwise it is delivered after
    ``delay_s`` + U(0, ``jitter_s``), plus ``reorder_delay_s`` with probability ``reorder`` (so it
    overtakes nothing and is overtaken by later ones); with probability ``duplicate`` a second
    copy follows with its own delay.
    """

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_delay_s: float = 0.005
    delay_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            require_range(f"faults.{name}", require_finite(f"faults.{name}", getattr(self, name)), 0.0, 1.0, hi_open=True)
        for name in ("reorder_delay_s", "delay_s", "jitter_s"):
            require_nonnegative(f"faults.{name}", getattr(self, name))


class FaultInjector:
    """Clock-free fault model: ``submit(t, item)`` schedules an item, ``due(t)`` returns the items
    whose delivery time has come, in delivery order. Deterministic for a seeded Generator and the
    same call sequence. ``log`` records what happened to each submitted item (by submit index)."""

    def __init__(self, faults: FaultConfig, rng: np.random.Generator) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ParameterError(f"rng must be a numpy.random.Generator, got {_tname(rng)}")
        self.faults = faults
        self._rng = rng
        self._pending: list[tuple[float, int, int, Any]] = []  # heap of (due, order, index, item)
        self._order = 0
        self.submitted = 0
        self.dropped = 0
        self.duplicated = 0
        self.reordered = 0
        self.delivered = 0

    def _delay(self) -> tuple[float, bool]:
        f = self.faults
        d = f.delay_s + (self._rng.uniform(0.0, f.jitter_s) if f.jitter_s > 0 else 0.0)
        held = f.reorder > 0 and self._rng.random() < f.reorder
        return d + (f.reorder_delay_s if held else 0.0), held

    def submit(self, t: float, item: Any) -> int:
        """Schedule ``item`` sent at ``t`` [s]; return its submit index."""
        index = self.submitted
        self.submitted += 1
        f = self.faults
        if f.loss > 0 and self._rng.random() < f.loss:
            self.dropped += 1
            return index
        copies = 2 if (f.duplicate > 0 and self._rng.random() < f.duplicate) else 1
        self.duplicated += copies - 1
        for _ in range(copies):
            d, held = self._delay()
            self.reordered += int(held)
            heapq.heappush(self._pending, (t + d, self._order, index, item))
            self._order += 1
        return index

    def due(self, t: float) -> list[Any]:
        """Items due at or before ``t``, oldest due first."""
        out = []
        while self._pending and self._pending[0][0] <= t:
            out.append(heapq.heappop(self._pending)[3])
        self.delivered += len(out)
        return out

    def pending(self) -> int:
        return len(self._pending)


class FaultyTransport:
    """Wrap a transport so its *outgoing* datagrams suffer :class:`FaultConfig` faults. Delayed
    datagrams leave on later ``send``/``poll`` calls (the send thread polls every tick, so the
    delay resolution is one send period). Pending datagrams are discarded on close."""

    def __init__(
        self,
        inner: Transport,
        faults: FaultConfig,
        rng: np.random.Generator,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.inner = inner
        self.injector = FaultInjector(faults, rng)
        self._clock = clock
        self._lock = threading.Lock()

    @property
    def address(self) -> tuple[str, int]:
        return self.inner.address

    def send(self, data: bytes, address: tuple[str, int]) -> None:
        with self._lock:
            now = self._clock()
            self.injector.submit(now, (data, address))
            due = self.injector.due(now)
        for d, a in due:
            self.inner.send(d, a)

    def recv(self) -> tuple[bytes, tuple[str, int]] | None:
        return self.inner.recv()

    def poll(self, now: float) -> None:
        with self._lock:
            due = self.injector.due(self._clock())
        for d, a in due:
            self.inner.send(d, a)
        self.inner.poll(now)

    def close(self) -> None:
        self.inner.close()


# --------------------------------------------------------------------------------------------
# endpoint: the threaded layer
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Outgoing:
    message: Message
    destinations: tuple[tuple[str, int], ...]
    published_at: float
    min_interval: float = 0.0  # [s] at most one frame of this type per interval (0: every tick)
    last_sent: float = -math.inf


class _RateLimitedLog:
    def __init__(self, interval_s: float = 1.0) -> None:
        self._interval = interval_s
        self._last: dict[str, float] = {}

    def warn(self, key: str, now: float, fmt: str, *args: Any) -> None:
        if now - self._last.get(key, -math.inf) >= self._interval:
            self._last[key] = now
            log.warning(fmt, *args)


class Endpoint:
    """One device's communication object (3.1.2): a send thread at ``link.send_rate_hz``, a
    receive thread, and lock-protected latest-value stores in both directions.

    The caller never blocks on the network: :meth:`publish` stores a message, :meth:`latest`
    returns the newest accepted one; both take the lock for microseconds. Authentication is on
    unless ``config.auth.enabled`` is False; the key comes from ``key`` or ``config.auth.key_file``.
    ``clock`` (monotonic, monitoring/pacing) and ``wall_clock`` (``sent_at``, skew check) are
    injectable. ``session`` defaults to ``time.time_ns()``, which grows across restarts.
    """

    def __init__(
        self,
        config: EndpointConfig,
        *,
        key: bytes | None = None,
        transport: Transport | None = None,
        schemas: SchemaRegistry | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        session: int | None = None,
        start: bool = True,
    ) -> None:
        self.config = config
        self.name = config.name
        self.device_type = config.device_type
        self._schemas = _schemas(schemas)
        if config.auth.enabled:
            if key is None:
                key = load_key(config.auth.key_file, config.auth.min_key_bytes)
            elif not isinstance(key, bytes) or len(key) < config.auth.min_key_bytes:
                raise KeyFileError(
                    f"endpoint {self.name}: key must be at least {config.auth.min_key_bytes} bytes, got "
                    f"{len(key) if isinstance(key, bytes) else _tname(key)}"
                )
            self._key: bytes | None = key
        else:
            log.warning("endpoint %s: authentication DISABLED by configuration (auth.enabled = false)", self.name)
            self._key = None
        self._policy = config.policy(self._schemas)
        self._dest = {p.name: self._policy.address_of(p.name) for p in config.peers}
        self._clock = clock
        self._wall = wall_clock
        self.session = time.time_ns() if session is None else int(session)
        if not 1 <= self.session <= MAX_COUNTER:
            raise ParameterError(f"session = {self.session} must be in [1, 2**63 - 1]")
        # one sequence counter per destination: a receiver's loss and replay accounting sees
        # every number its sender used for it (a shared counter over several destinations
        # left gaps each receiver counted as loss)
        self._seq: dict[tuple[str, int], int] = {}
        self._transport: Transport = (
            transport
            if transport is not None
            else UdpTransport(config.host, config.port, receive_buffer_bytes=config.link.receive_buffer_bytes)
        )
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._state = ReceiverState(self._policy)
        self._out_lock = threading.Lock()
        self._outgoing: dict[str, _Outgoing] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closed = False
        self._started = False
        self._warn = _RateLimitedLog()
        self._stats = {
            "sent": 0,
            "send_errors": 0,
            "suppressed_stale": 0,
            "ticks": 0,
            "late_ticks": 0,
            "internal_errors": 0,
        }
        if start:
            self.start()

    # ---- lifecycle
    @property
    def address(self) -> tuple[str, int]:
        return self._transport.address

    @property
    def peers(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.config.peers)

    @property
    def closed(self) -> bool:
        return self._closed

    def start(self) -> None:
        """Start the send and receive threads (once)."""
        if self._closed:
            raise RuntimeError(f"endpoint {self.name} is closed")
        if self._started:
            return
        self._started = True
        for target, role in ((self._send_loop, "send"), (self._recv_loop, "recv")):
            t = threading.Thread(target=target, name=f"comms-{role}-{self.name}", daemon=True)
            self._threads.append(t)
            t.start()

    def close(self, timeout: float = 2.0) -> None:
        """Stop and join both threads, close the socket. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
            if t.is_alive():
                log.error("endpoint %s: thread %s did not stop within %.1f s", self.name, t.name, timeout)
        self._transport.close()
        with self._arrived:
            self._arrived.notify_all()

    def __enter__(self) -> Endpoint:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---- outgoing
    def now(self) -> float:
        return self._clock()

    def publish(self, message: Message, to: Iterable[str] | None = None, *, max_rate_hz: float | None = None) -> Message:
        """Validate ``message`` (raises :class:`SchemaError`) and make it the latest of its type;
        the send thread sends it every tick to ``to`` (default: all peers) until it is replaced,
        unpublished, or older than ``link.publish_timeout_s`` (a hung publisher then falls silent
        and its peers' watchdogs fire, rather than repeating stale data). ``max_rate_hz`` sends
        this type at most that often (status at 100 Hz on an 800 Hz link); the limit carries over
        when the type is published again."""
        if message.device_type is not self.device_type:
            raise SchemaError(
                f"endpoint {self.name} is a {self.device_type.value}; message says {message.device_type.value}"
            )
        msg = validate_message(message, self._schemas)
        if to is None:
            dests = tuple(self._dest.values())
        else:
            names = list(to)
            unknown = sorted(set(names) - set(self._dest))
            if unknown:
                raise ParameterError(f"publish(to=...): {unknown} are not peers of {self.name}; peers: {sorted(self._dest)}")
            dests = tuple(self._dest[n] for n in names)
        interval = 0.0
        if max_rate_hz is not None:
            require_positive("publish(max_rate_hz=...)", max_rate_hz)
            interval = 1.0 / float(max_rate_hz)
        with self._out_lock:
            prev = self._outgoing.get(msg.msg_type)
            out = _Outgoing(msg, dests, self._clock(), interval)
            if prev is not None:
                out.last_sent = prev.last_sent
            self._outgoing[msg.msg_type] = out
        return msg

    def unpublish(self, msg_type: str) -> None:
        with self._out_lock:
            self._outgoing.pop(msg_type, None)

    def _send_tick(self, now: float) -> None:
        with self._out_lock:
            items = list(self._outgoing.values())
        timeout = self.config.link.publish_timeout_s
        for out in items:
            if now - out.published_at > timeout:
                self._stats["suppressed_stale"] += 1
                continue
            if out.min_interval > 0.0:
                # half a tick of slack, so a 100 Hz limit on an 800 Hz tick grid is not 89 Hz
                if now - out.last_sent < out.min_interval - 0.5 / self.config.link.send_rate_hz:
                    continue
                out.last_sent = now
            sent_at = self._wall()
            for dest in out.destinations:
                seq = self._seq.get(dest, 0) + 1
                self._seq[dest] = seq
                frame = Frame(self.name, self.session, seq, sent_at, out.message)
                data = encode(frame, self._key, max_packet_bytes=self.config.link.max_packet_bytes, validate=False)
                try:
                    self._transport.send(data, dest)
                    self._stats["sent"] += 1
                except OSError as exc:
                    self._stats["send_errors"] += 1
                    self._warn.warn("send", now, "endpoint %s: send to %s failed: %s", self.name, dest, exc)
        self._transport.poll(now)

    def _send_loop(self) -> None:
        period = 1.0 / self.config.link.send_rate_hz
        next_t = self._clock()
        while not self._stop.is_set():
            now = self._clock()
            try:
                self._send_tick(now)
            except Exception:  # keep sending other types; a bug here must not kill the link silently
                self._stats["internal_errors"] += 1
                log.exception("endpoint %s: send tick failed", self.name)
            self._stats["ticks"] += 1
            next_t += period
            delay = next_t - self._clock()
            if delay > 0:
                self._stop.wait(delay)
            else:
                self._stats["late_ticks"] += 1
                if -delay > period:  # fell behind by more than a tick: skip, do not burst
                    next_t = self._clock()

    # ---- incoming
    def _recv_loop(self) -> None:
        # Event-driven: the socket wakes us on arrival (lowest latency); its 10 ms timeout only
        # serves to notice close().
        while not self._stop.is_set():
            try:
                got = self._transport.recv()
            except OSError as exc:
                if self._stop.is_set():
                    break
                self._warn.warn("recv", self._clock(), "endpoint %s: receive failed: %s", self.name, exc)
                continue
            if got is None:
                continue
            data, source = got
            try:
                now = self._clock()
                result = parse(data, self._key, self._policy, wall=self._wall(), source=source)
                with self._arrived:
                    if isinstance(result, Rejection):
                        self._state.reject(result)
                    else:
                        result = self._state.admit(result, now, source)
                        if isinstance(result, Received):
                            self._arrived.notify_all()
                if isinstance(result, Rejection):
                    self._warn.warn(
                        result.reason.value, now, "endpoint %s: rejected datagram from %s: %s (%s)",
                        self.name, source, result.reason.value, result.detail,
                    )
            except Exception:  # a bug in the receive path must not stop the watchdog inputs
                self._stats["internal_errors"] += 1
                log.exception("endpoint %s: receive path failed", self.name)

    def latest(self, peer: str, msg_type: str) -> Received | None:
        """The newest accepted ``msg_type`` from ``peer``, or None. Never older than a previous
        return for the same (peer, msg_type) within one peer session."""
        with self._lock:
            return self._state.latest(peer, msg_type)

    def wait_for(self, peer: str, msg_type: str, timeout: float, *, after_seq: int = 0) -> Received | None:
        """Block up to ``timeout`` [s] for a ``msg_type`` from ``peer`` with seq > ``after_seq``
        (handshakes, tests); None on timeout. Not for control loops."""
        deadline = self._clock() + timeout
        with self._arrived:
            while True:
                r = self._state.latest(peer, msg_type)
                if r is not None and r.seq > after_seq:
                    return r
                remaining = deadline - self._clock()
                if remaining <= 0 or self._closed:
                    return None
                self._arrived.wait(remaining)

    def peer_alive(self, peer: str, now: float | None = None, timeout: float | None = None) -> bool:
        """Watchdog query: a frame from ``peer`` was accepted within ``timeout`` (default
        ``link.watchdog_s``) before ``now`` (default: the endpoint clock)."""
        with self._lock:
            return self._state.peer_alive(peer, self._clock() if now is None else now, timeout)

    def peer_status(self, peer: str, now: float | None = None) -> PeerStatus:
        with self._lock:
            return self._state.peer_status(peer, self._clock() if now is None else now)

    def connected(self, now: float | None = None) -> dict[str, bool]:
        """Connectivity flag of every peer (the c_t of eq. 3.8): ``peer_alive`` for each."""
        with self._lock:
            t = self._clock() if now is None else now
            return {p: self._state.peer_alive(p, t) for p in self._dest}

    def counters(self) -> dict[str, int]:
        """Rejections by reason, accepted, and the send side's statistics."""
        with self._lock:
            out = self._state.counters()
        out.update(self._stats)
        return out


# --------------------------------------------------------------------------------------------
# hostile packets (for fuzzing any receiver)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class HostilePacket:
    """A datagram a receiver must refuse, with the reasons it may legitimately give."""

    data: bytes
    family: str
    expected: frozenset[Reason]
    source: tuple[str, int] | None = None


def random_payload(schema: Schema, rng: np.random.Generator) -> dict[str, Any]:
    """A random payload that satisfies ``schema`` (every field drawn inside its bounds;
    quaternions normalised Gaussians). For round-trip and fuzz tests of any receiver."""
    out: dict[str, Any] = {}
    for f in schema.fields:
        k = f.kind
        if k is FieldKind.real:
            out[f.name] = float(rng.uniform(f.lo, f.hi))
        elif k is FieldKind.integer:
            out[f.name] = int(rng.integers(int(f.lo), int(f.hi), endpoint=True))
        elif k is FieldKind.boolean:
            out[f.name] = bool(rng.integers(2))
        elif k is FieldKind.text:
            n = int(rng.integers(0, f.length + 1))
            out[f.name] = "".join(chr(int(c)) for c in rng.integers(97, 123, size=n))
        elif k is FieldKind.choice:
            out[f.name] = f.choices[int(rng.integers(len(f.choices)))]
        elif k is FieldKind.vector:
            if f.unit_norm:
                v = rng.standard_normal(f.length)
                v = v / np.linalg.norm(v)
            else:
                v = rng.uniform(f.lo, f.hi, size=f.length)
            out[f.name] = tuple(float(x) for x in v)
        else:
            n = int(rng.integers(0, min(f.length, len(f.choices)) + 1))
            picks = rng.choice(len(f.choices), size=n, replace=False)
            out[f.name] = tuple(f.choices[int(i)] for i in sorted(picks))
    return out


def random_message(
    msg_type: str,
    rng: np.random.Generator,
    *,
    timestamp: float,
    device_type: DeviceType | None = None,
    device_state: DeviceState | None = None,
    schemas: SchemaRegistry | None = None,
) -> Message:
    """A valid random :class:`Message` of the latest version of ``msg_type``."""
    schema = _schemas(schemas).latest(msg_type)
    dtype = device_type if device_type is not None else sorted(schema.senders, key=lambda d: d.value)[0]
    states = list(DeviceState)
    dstate = device_state if device_state is not None else states[int(rng.integers(len(states)))]
    return Message(msg_type, dtype, dstate, float(timestamp), random_payload(schema, rng), schema.version)


def _raw_envelope(frame: Frame) -> list[Any]:
    m = frame.message
    return [
        m.msg_type, m.version, frame.sender, frame.session, frame.seq, float(frame.sent_at),
        m.device_type.value, m.device_state.value, float(m.timestamp), dict(m.payload),
    ]


def _sign(obj: Any, key: bytes | None) -> bytes:
    return _seal(msgpack.packb(obj, use_bin_type=True), key)


def _wrong_value(spec: FieldSpec, rng: np.random.Generator) -> tuple[Any, Reason]:
    """A value for ``spec`` that its strict wire check must refuse, and the reason."""
    k = spec.kind
    wrong_types: list[Any] = ["x", b"\x00", None, {"a": 1}, [1.0], True, 3, 2.5]
    if k is FieldKind.real:
        choice = rng.integers(5)
        if choice == 0:
            return float("nan"), Reason.schema_violation
        if choice == 1:
            return float(rng.choice([math.inf, -math.inf])), Reason.schema_violation
        if choice == 2:
            return spec.hi + 1.0 + abs(spec.hi), Reason.schema_violation
        if choice == 3:
            return int(spec.lo), Reason.wrong_type  # an int where a float belongs
        return wrong_types[rng.integers(6)], Reason.wrong_type
    if k is FieldKind.integer:
        choice = rng.integers(3)
        if choice == 0:
            return int(spec.hi) + 1 + int(rng.integers(1000)), Reason.schema_violation
        if choice == 1:
            return float(spec.lo), Reason.wrong_type
        return [True, "1", None, [1]][rng.integers(4)], Reason.wrong_type
    if k is FieldKind.boolean:
        return [1, 0, "true", None, 1.0][rng.integers(5)], Reason.wrong_type
    if k in (FieldKind.choice, FieldKind.text):
        if k is FieldKind.choice and rng.integers(2) == 0:
            return "not_a_" + spec.choices[0], Reason.schema_violation
        return [1, 1.0, b"bytes", None, ["a"]][rng.integers(5)], Reason.wrong_type
    if k is FieldKind.vector:
        choice = rng.integers(6)
        if choice == 0:
            return [0.0] * (spec.length + 1 + int(rng.integers(3))), Reason.schema_violation
        if choice == 1:
            return [0.0] * max(0, spec.length - 1 - int(rng.integers(spec.length))), Reason.schema_violation
        if choice == 2:
            v = [0.0] * spec.length
            v[int(rng.integers(spec.length))] = float("nan")
            return v, Reason.schema_violation
        if choice == 3:
            v = [0.0] * spec.length
            v[int(rng.integers(spec.length))] = 1  # int element
            return v, Reason.wrong_type
        if choice == 4:
            v = [spec.hi * 2.0 + 1.0] * spec.length
            return v, Reason.schema_violation
        return ["1.0", 1.0, {"x": 1.0}, None][rng.integers(4)], Reason.wrong_type
    # choice_set
    choice = rng.integers(4)
    if choice == 0:
        return ["bogus"], Reason.schema_violation
    if choice == 1:
        return [spec.choices[0], spec.choices[0]], Reason.schema_violation
    if choice == 2:
        return [1], Reason.wrong_type
    return spec.choices[0], Reason.wrong_type  # a bare string, not a list


def hostile_packets(
    accepted: Sequence[tuple[Frame, bytes]],
    key: bytes,
    policy: ReceiverPolicy,
    rng: np.random.Generator,
    n: int,
    *,
    wall: float,
) -> Iterator[HostilePacket]:
    """Yield ``n`` datagrams a receiver with ``policy`` and ``key`` must refuse, after it has
    accepted ``accepted`` (frames and their datagrams, in order); ``wall`` is the receiver's wall
    clock [s] when it will see them. The policy must require authentication.

    Families (cycled in turn): bit flips, truncation, trailing and oversize bytes, random garbage,
    unsigned and wrongly signed fresh frames, exact replays, old-session and already-seen
    re-signed frames, late frames (unseen numbers inside the window, older than the newest),
    re-signed frames whose envelope or payload violates the schema (type swaps, NaN/inf, ranges,
    lengths, enums, missing/extra fields, forbidden sender type), re-signed garbage bodies,
    unknown senders, wrong device types, spoofed source addresses and skewed clocks. Each packet
    carries the set of reasons that are correct for it: one, except for random garbage and for
    late frames (out of order the first time, replay after that).
    """
    if not accepted:
        raise ParameterError("hostile_packets needs at least one accepted (frame, datagram) pair")
    if isinstance(n, bool) or n < 0:
        raise ParameterError(f"n = {n!r} must be >= 0")
    if not policy.auth_required:
        raise ParameterError("hostile_packets assumes a receiver that requires authentication")
    require_finite("wall", wall)
    frames = [f for f, _ in accepted]
    datagrams = [d for _, d in accepted]
    seq_hi = max(f.seq for f in frames)
    maxb = policy.max_packet_bytes
    skew = policy.max_clock_skew_s
    wrong_key = bytes(rng.integers(0, 256, size=len(key), dtype=np.uint8))
    intruder = "intruder"
    while intruder in policy.peers:
        intruder += "_x"

    def src(frame: Frame) -> tuple[str, int]:
        return policy.address_of(frame.sender)

    def fresh(frame: Frame) -> list[Any]:
        env = _raw_envelope(frame)
        env[4] = seq_hi + 1 + int(rng.integers(1_000_000))  # would be newest: only its flaw rejects it
        env[5] = float(wall)
        return env

    def stale_or(frame: Frame, reason: Reason) -> frozenset[Reason]:
        # an old datagram whose sent_at has left the skew window is refused for that first
        if skew > 0 and abs(frame.sent_at - wall) > skew:
            return frozenset({Reason.clock_skew})
        return frozenset({reason})

    # unseen sequence numbers inside each sender's replay window, older than its newest frame:
    # re-signed frames with these are late (out of order), never applied
    by_sender: dict[str, list[Frame]] = {}
    for f in frames:
        by_sender.setdefault(f.sender, []).append(f)
    late_slots: list[tuple[Frame, int]] = []
    for sender, fs in by_sender.items():
        newest = max(fs, key=lambda f: (f.session, f.seq))
        seen = {f.seq for f in fs if f.session == newest.session}
        lo = max(1, newest.seq - policy.replay_window + 1)
        late_slots += [(newest, q) for q in range(lo, newest.seq) if q not in seen]

    families = [
        "bit_flip", "truncate", "trailing", "oversize", "garbage", "unsigned", "wrong_key", "replay",
        "old_session", "old_seq", "envelope", "payload", "garbage_body", "unknown_sender",
        "wrong_device_type", "clock_skew",
    ]
    if late_slots:
        families.append("late")
    if policy.check_source_address:
        families.append("spoofed_source")
    for i in range(n):
        family = families[i % len(families)]
        j = int(rng.integers(len(frames)))
        frame, good = frames[j], datagrams[j]
        s = src(frame)
        if family == "bit_flip":
            data = bytearray(good)
            pos = int(rng.integers(len(data)))
            bit = 1 << int(rng.integers(8))
            data[pos] ^= bit
            if pos < 3:
                exp = {Reason.malformed}
            elif pos == 3:
                exp = {Reason.unauthenticated} if bit == FLAG_MAC else {Reason.malformed}
            elif pos < HEADER_SIZE:
                new_len = struct.unpack_from(">H", data, 4)[0]
                old_len = struct.unpack_from(">H", good, 4)[0]
                exp = {Reason.truncated} if new_len > old_len else {Reason.malformed}
            else:
                exp = {Reason.bad_mac}
            yield HostilePacket(bytes(data), family, frozenset(exp), s)
        elif family == "truncate":
            cut = int(rng.integers(len(good)))
            yield HostilePacket(good[:cut], family, frozenset({Reason.truncated}), s)
        elif family == "trailing":
            extra = int(rng.integers(1, max(2, maxb - len(good) + 1)))
            data = good + bytes(rng.integers(0, 256, size=extra, dtype=np.uint8))
            exp = {Reason.oversized} if len(data) > maxb else {Reason.malformed}
            yield HostilePacket(data, family, frozenset(exp), s)
        elif family == "oversize":
            size = maxb + 1 + int(rng.integers(min(4096, MAX_DATAGRAM - maxb)))
            data = (good * (size // len(good) + 1))[:size]
            yield HostilePacket(data, family, frozenset({Reason.oversized}), s)
        elif family == "garbage":
            size = int(rng.integers(0, maxb + 64))
            data = bytearray(rng.integers(0, 256, size=size, dtype=np.uint8).tobytes())
            if size >= 2 and rng.integers(2) == 0:
                data[0:2] = MAGIC  # sometimes get past the magic
                if size >= 3:
                    data[2] = WIRE_VERSION
            exp = {Reason.malformed, Reason.truncated, Reason.oversized, Reason.unauthenticated, Reason.bad_mac}
            yield HostilePacket(bytes(data), family, frozenset(exp), s)
        elif family == "unsigned":
            yield HostilePacket(_sign(fresh(frame), None), family, frozenset({Reason.unauthenticated}), s)
        elif family == "wrong_key":
            yield HostilePacket(_sign(fresh(frame), wrong_key), family, frozenset({Reason.bad_mac}), s)
        elif family == "replay":
            yield HostilePacket(good, family, stale_or(frame, Reason.replay), s)
        elif family == "old_session":
            env = fresh(frame)
            env[3] = frame.session - 1 - int(rng.integers(min(1000, frame.session - 1) + 1)) if frame.session > 1 else 0
            exp = {Reason.replay} if env[3] >= 1 else {Reason.schema_violation}
            yield HostilePacket(_sign(env, key), family, frozenset(exp), s)
        elif family == "late":
            newest, q = late_slots[int(rng.integers(len(late_slots)))]
            env = _raw_envelope(newest)
            env[4], env[5] = q, float(wall)
            # the first copy of a late number is out of order; once seen, the next is a replay
            yield HostilePacket(_sign(env, key), family, frozenset({Reason.out_of_order, Reason.replay}), src(newest))
        elif family == "old_seq":
            # a re-signed frame with a sequence number already accepted (same content or not)
            old = frames[int(rng.integers(len(frames)))]
            yield HostilePacket(_sign(_raw_envelope(old), key), family, stale_or(old, Reason.replay), src(old))
        elif family == "envelope":
            env = fresh(frame)
            choice = int(rng.integers(11))
            if choice == 0:
                obj: Any = {"msg_type": env[0]}
                exp = {Reason.wrong_type}
            elif choice == 1:
                obj = env[: int(rng.integers(len(env)))] if rng.integers(2) else env + [0]
                exp = {Reason.schema_violation}
            elif choice == 2:
                idx = int(rng.integers(len(ENVELOPE_FIELDS)))
                swap = {str: 7, int: "7", float: "7.0", dict: [1, 2]}[ENVELOPE_FIELDS[idx][1]]
                env[idx] = swap
                obj, exp = env, {Reason.wrong_type}
            elif choice == 3:
                env[0] = "no_such_type"
                obj, exp = env, {Reason.schema_violation}
            elif choice == 4:
                env[1] = 99
                obj, exp = env, {Reason.schema_violation}
            elif choice == 5:
                env[4] = int(rng.choice([0, -1, -(2**63)]))
                obj, exp = env, {Reason.schema_violation}
            elif choice == 6:
                env[3] = 0
                obj, exp = env, {Reason.schema_violation}
            elif choice == 7:
                env[5] = float(rng.choice([math.nan, math.inf, -1.0]))
                obj, exp = env, {Reason.schema_violation}
            elif choice == 8:
                env[8] = float(rng.choice([math.nan, math.inf, -math.inf]))
                obj, exp = env, {Reason.schema_violation}
            elif choice == 9:
                env[7] = "dancing"
                obj, exp = env, {Reason.schema_violation}
            else:
                env[6] = "toaster"
                obj, exp = env, {Reason.schema_violation}
            yield HostilePacket(_sign(obj, key), family, frozenset(exp), s)
        elif family == "payload":
            env = fresh(frame)
            schema = policy.schemas.get(frame.message.msg_type, frame.message.version)
            assert schema is not None  # accepted frames have schemas (internal invariant)
            payload = dict(env[9])
            choice = int(rng.integers(4))
            if choice == 0:
                payload.pop(schema.fields[int(rng.integers(len(schema.fields)))].name)
                exp = {Reason.schema_violation}
            elif choice == 1:
                payload["extra_" + str(int(rng.integers(100)))] = 1.0
                exp = {Reason.schema_violation}
            else:
                spec = schema.fields[int(rng.integers(len(schema.fields)))]
                payload[spec.name], reason = _wrong_value(spec, rng)
                exp = {reason}
            env[9] = payload
            yield HostilePacket(_sign(env, key), family, frozenset(exp), s)
        elif family == "garbage_body":
            size = int(rng.integers(0, min(256, maxb - HEADER_SIZE - TAG_SIZE)))
            body = rng.integers(0, 256, size=size, dtype=np.uint8).tobytes()
            exp = {Reason.malformed, Reason.wrong_type, Reason.schema_violation}
            yield HostilePacket(_seal(body, key), family, frozenset(exp), s)
        elif family == "unknown_sender":
            env = fresh(frame)
            env[2] = intruder
            yield HostilePacket(_sign(env, key), family, frozenset({Reason.unknown_peer}), s)
        elif family == "spoofed_source":
            env = fresh(frame)
            bad = (s[0], s[1] + 1 if s[1] < 65535 else s[1] - 1)
            yield HostilePacket(_sign(env, key), family, frozenset({Reason.unknown_peer}), bad)
        elif family == "wrong_device_type":
            env = fresh(frame)
            others = [d.value for d in DeviceType if d is not policy.peers[frame.sender].device_type]
            env[6] = others[int(rng.integers(len(others)))]
            yield HostilePacket(_sign(env, key), family, frozenset({Reason.unknown_peer}), s)
        else:  # clock_skew
            env = fresh(frame)
            if skew > 0:
                env[5] = float(wall) + float(rng.choice([-1.0, 1.0])) * (skew + 1.0 + float(rng.uniform(0, 1000)))
                exp = {Reason.clock_skew} if env[5] > 0 else {Reason.schema_violation}
            else:  # no skew check to hit: a non-positive send time is a schema violation
                env[5] = -float(rng.uniform(0, 1000))
                exp = {Reason.schema_violation}
            yield HostilePacket(_sign(env, key), family, frozenset(exp), s)


# --------------------------------------------------------------------------------------------
# command line: key generation
# --------------------------------------------------------------------------------------------


def _main(argv: Sequence[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m teleonudge.plant.comms", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    kg = sub.add_parser("keygen", help="create a shared HMAC key file (hex, mode 0600)")
    kg.add_argument("path")
    kg.add_argument("--bytes", type=int, default=32)
    kg.add_argument("--force", action="store_true", help="overwrite an existing file")
    sub.add_parser("schemas", help="print the message schemas")
    args = parser.parse_args(argv)
    if args.cmd == "keygen":
        p = write_key_file(args.path, args.bytes, overwrite=args.force)
        print(f"wrote {args.bytes}-byte key to {p} (mode 0600)")
    else:
        print(_default_registry().describe())
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
