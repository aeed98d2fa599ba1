"""Device-local state machines and the central supervisor (thesis 3.1.1, 3.1.3, 3.5.1, eq. 3.8).

Each device (operator interface, avatar, haptic device) runs a :class:`DeviceStateMachine`
over the local states offline, idle, standby, handshake, awaiting_engagement, engaged, pause,
home, error, stop. It reads the global state broadcast by the supervisor as a *requested*
mode and may reject it (fault, e-stop, not at its origin pose, a local veto), and it goes to a
safe holding state on its own when its peer (the central controller) is lost.

The central :class:`Supervisor` aggregates the local states and connectivity flags into the
global state ``s_t`` with the deterministic transition function :func:`supervisor_transition`
(eq. 3.8, extended by the operator command of the tick and the time spent in ``s_{t-1}``):

    s_t = F(s_{t-1}, s_op, s_av, s_ha, c_op, c_av, c_ha, command, elapsed)

Guards (3.5.1), in priority order:

1. a ``stop`` command enters **stop** from every state; stop is left only by ``reset``
   (to standby). A connected device reporting local stop (its e-stop) also enters stop.
2. offline -> idle on ``start``; idle/standby -> offline on ``shutdown``.
3. idle -> standby only with operator and avatar connected; idle/standby -> handshake only
   with operator and avatar (and every other device, because the handshake aligns all of
   them) connected and no device in error.
4. dropouts: standby falls back to idle when operator or avatar disconnects; handshake,
   awaiting_engagement, engaged and pause fall back to standby when any device disconnects;
   home falls back to standby when the avatar disconnects. A device in error sends every
   session state to standby.
5. handshake -> awaiting_engagement (and home -> awaiting_engagement) only once every
   handshake device (the avatar, by default also the haptic handle) reports its handshake
   pose reached, i.e. its local state is awaiting_engagement.
6. awaiting_engagement -> engaged only on an ``engage`` command with all devices connected
   and all of them in awaiting_engagement; pause -> engaged on ``resume`` with all devices
   connected and holding in pause (thesis: pause "can resume to engaged"; can be disabled).
7. devices that do not follow the requested state within the settle time are treated as
   having rejected it: the supervisor settles back (engaged -> awaiting_engagement when every
   device that is not engaged is still in awaiting_engagement, i.e. refused engagement at
   its origin pose — the engaged ones return to it or re-align; otherwise standby; a
   handshake device that left its origin pose in awaiting_engagement -> handshake; anything
   else -> standby). Within the settle time after entering standby (typically a reset) a
   device still reporting stop is taken to be following the stop it was asked for; after it,
   the stop is a held e-stop and the system stops again. A fresh e-stop in that window
   reaches the global state at most settle_time late; the device itself is already stopped.

A disconnected device's reported local state is ignored (it is stale). Device machines:
local awaiting_engagement always means "at the origin pose as of this tick"; the home pose
is an engagement origin (home -> awaiting_engagement once reached), so a device at home
reports ``at_origin`` from then on.

Components are clock-free: ``update(..., t)`` with the runtime's time in seconds, intended at
``f_exec = 100`` Hz. Every transition (and every refused command or rejected request) is kept
as a :class:`TransitionRecord` whose :meth:`~TransitionRecord.as_dict` is the JSONL payload of
the recommender log.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from teleonudge.models.config import (
    ParameterError,
    load_section,
    packaged_config_path,
    require_finite,
    require_positive,
)

__all__ = [
    "Device",
    "DEVICES",
    "LocalState",
    "GlobalState",
    "Command",
    "STATE_CODES",
    "SESSION_STATES",
    "SupervisorConfig",
    "Decision",
    "DeviceInputs",
    "LocalDecision",
    "TransitionRecord",
    "supervisor_transition",
    "device_transition",
    "Supervisor",
    "DeviceStateMachine",
]


class Device(str, enum.Enum):
    """The three devices whose local states and connectivity feed eq. 3.8."""

    operator = "operator"  # VR operator interface (HMD, UI)
    avatar = "avatar"  # robot side: arm + head (+ aggregation node)
    haptic = "haptic"  # sigma.7 (or the virtual haptic device)


#: Device order wherever the three form a tuple (op, av, ha as in eq. 3.8).
DEVICES: tuple[Device, ...] = (Device.operator, Device.avatar, Device.haptic)

#: Numeric code of every state name, shared by local and global states (sensor-log columns).
STATE_CODES: Mapping[str, int] = {
    "offline": 0,
    "idle": 1,
    "standby": 2,
    "handshake": 3,
    "awaiting_engagement": 4,
    "engaged": 5,
    "pause": 6,
    "home": 7,
    "error": 8,
    "stop": 9,
}


class LocalState(str, enum.Enum):
    """A device's own mode (3.1.1)."""

    offline = "offline"
    idle = "idle"
    standby = "standby"
    handshake = "handshake"
    awaiting_engagement = "awaiting_engagement"
    engaged = "engaged"
    pause = "pause"
    home = "home"
    error = "error"
    stop = "stop"

    @property
    def code(self) -> int:
        """Numeric code for the sensor logs (:data:`STATE_CODES`)."""
        return STATE_CODES[self.value]


class GlobalState(str, enum.Enum):
    """The supervisor's global system state s_t (3.1.3, 3.5.1)."""

    offline = "offline"  # system not running, no device control active
    idle = "idle"  # running, listening for start requests, no control output
    standby = "standby"  # control loops active in a safe hold, no teleoperation
    handshake = "handshake"  # aligning frames, moving devices to their origin poses
    awaiting_engagement = "awaiting_engagement"  # all devices in origin, operator may engage
    engaged = "engaged"  # operator has authority
    pause = "pause"  # teleoperation suspended in a safe hold, may resume
    home = "home"  # autonomous motion to the home pose
    stop = "stop"  # safety override, left only by an explicit reset

    @property
    def code(self) -> int:
        """Numeric code for the sensor logs (:data:`STATE_CODES`)."""
        return STATE_CODES[self.value]


class Command(str, enum.Enum):
    """Operator / experimenter commands handled by the supervisor."""

    start = "start"  # offline -> idle
    shutdown = "shutdown"  # idle, standby -> offline
    standby = "standby"  # idle -> standby (guarded); any session state -> standby
    handshake = "handshake"  # idle, standby, awaiting_engagement -> handshake (guarded)
    engage = "engage"  # awaiting_engagement -> engaged (guarded)
    pause = "pause"  # engaged -> pause
    resume = "resume"  # pause -> engaged (guarded)
    home = "home"  # standby, awaiting_engagement, engaged, pause -> home
    stop = "stop"  # every state -> stop
    reset = "reset"  # stop -> standby


# Module-level aliases: attribute access on an Enum class costs ~170 ns in Python 3.11, which
# dominated the exhaustive check of F; the transition functions use these names.
_G_offline = GlobalState.offline
_G_idle = GlobalState.idle
_G_standby = GlobalState.standby
_G_handshake = GlobalState.handshake
_G_awaiting_engagement = GlobalState.awaiting_engagement
_G_engaged = GlobalState.engaged
_G_pause = GlobalState.pause
_G_home = GlobalState.home
_G_stop = GlobalState.stop
_L_offline = LocalState.offline
_L_idle = LocalState.idle
_L_standby = LocalState.standby
_L_handshake = LocalState.handshake
_L_awaiting_engagement = LocalState.awaiting_engagement
_L_engaged = LocalState.engaged
_L_pause = LocalState.pause
_L_home = LocalState.home
_L_error = LocalState.error
_L_stop = LocalState.stop
_C_start = Command.start
_C_shutdown = Command.shutdown
_C_standby = Command.standby
_C_handshake = Command.handshake
_C_engage = Command.engage
_C_pause = Command.pause
_C_resume = Command.resume
_C_home = Command.home
_C_stop = Command.stop
_C_reset = Command.reset

#: Global states in which a teleoperation session is set up or running.
SESSION_STATES: frozenset[GlobalState] = frozenset(
    {
        GlobalState.handshake,
        GlobalState.awaiting_engagement,
        GlobalState.engaged,
        GlobalState.pause,
        GlobalState.home,
    }
)

#: Devices that must stay connected for standby (and be connected to leave idle), 3.5.1.
START_DEVICES: tuple[Device, ...] = (Device.operator, Device.avatar)


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SupervisorConfig:
    """Timing and guard options of the supervisor (``configs/plant/supervisor.toml``)."""

    update_rate_hz: float = 100.0  # f_exec [Hz]
    settle_time: float = 0.05  # [s] tolerated lag of device reports after a transition
    handshake_timeout: float = 30.0  # [s]
    home_timeout: float = 60.0  # [s]
    handshake_devices: tuple[Device, ...] = (Device.avatar, Device.haptic)
    allow_resume_from_pause: bool = True
    #: positions of handshake_devices in DEVICES (derived)
    handshake_index: tuple[int, ...] = dataclasses.field(init=False, repr=False, compare=False, default=())

    def __post_init__(self) -> None:
        require_positive("update_rate_hz", self.update_rate_hz)
        require_positive("settle_time", self.settle_time)
        require_positive("handshake_timeout", self.handshake_timeout)
        require_positive("home_timeout", self.home_timeout)
        period = 1.0 / self.update_rate_hz
        if self.settle_time < period * (1.0 - 1e-9):
            raise ParameterError(
                f"settle_time = {self.settle_time} s must be at least one update period "
                f"(1/update_rate_hz = {period} s) so a device has one tick to follow"
            )
        for name in ("handshake_timeout", "home_timeout"):
            if getattr(self, name) <= self.settle_time:
                raise ParameterError(f"{name} = {getattr(self, name)} s must exceed settle_time = {self.settle_time} s")
        try:
            devices = tuple(Device(d) for d in self.handshake_devices)
        except ValueError as exc:
            raise ParameterError(
                f"handshake_devices = {list(self.handshake_devices)} must be drawn from "
                f"{[d.value for d in DEVICES]}"
            ) from exc
        if Device.avatar not in devices:
            raise ParameterError(
                "handshake_devices must include 'avatar' (3.5.1: awaiting_engagement only once the "
                f"avatar is in its handshake pose), got {[d.value for d in devices]}"
            )
        if len(set(devices)) != len(devices):
            raise ParameterError(f"handshake_devices has duplicates: {[d.value for d in devices]}")
        if not isinstance(self.allow_resume_from_pause, bool):
            raise ParameterError(f"allow_resume_from_pause must be true or false, got {self.allow_resume_from_pause!r}")
        # keep the devices in the canonical order so two equal configs compare equal
        object.__setattr__(self, "handshake_devices", tuple(d for d in DEVICES if d in devices))
        object.__setattr__(self, "handshake_index", tuple(DEVICES.index(d) for d in self.handshake_devices))

    @classmethod
    def from_config(cls, source: str | Path | None = None) -> SupervisorConfig:
        """Read a supervisor config file (default: the packaged ``plant/supervisor.toml``)."""
        path = packaged_config_path("plant/supervisor") if source is None else source
        return load_section(cls, path)


# --------------------------------------------------------------------------------------------
# records
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class TransitionRecord:
    """One logged event of a state machine: a transition, a refused command or a rejected
    request. ``machine`` is ``"supervisor"`` or a device name; times in seconds."""

    t: float
    machine: str
    prev: str
    next: str
    reason: str
    command: str | None = None  # supervisor: the operator command of the tick
    accepted: bool | None = None  # supervisor: was the command applied; device: False = rejected request
    requested: str | None = None  # device: the global state it was asked for

    def as_dict(self) -> dict[str, Any]:
        """The JSON-ready payload (keys ``machine, from, to, reason, command, accepted,
        requested``) for the ``transition`` records of the recommender log."""
        return {
            "machine": self.machine,
            "from": self.prev,
            "to": self.next,
            "reason": self.reason,
            "command": self.command,
            "accepted": self.accepted,
            "requested": self.requested,
        }


# --------------------------------------------------------------------------------------------
# the supervisor's transition function (eq. 3.8)
# --------------------------------------------------------------------------------------------


class Decision(NamedTuple):
    """Result of :func:`supervisor_transition`: the next global state and why.

    ``accepted`` is None when the tick carried no command, True when the command caused the
    transition, False when it was refused or pre-empted by a safety rule."""

    next: GlobalState
    reason: str
    command: Command | None = None
    accepted: bool | None = None


_OP, _AV, _HA = 0, 1, 2  # positions in DEVICES


_DEVICE_NAMES = tuple(d.value for d in DEVICES)


def _names(idx: Iterable[int]) -> str:
    return ", ".join([_DEVICE_NAMES[i] for i in idx])


def _states(idx: Iterable[int], lo: tuple[LocalState, ...]) -> str:
    # ``_value_`` rather than ``.value``: the Enum property is slow in the exhaustive check
    return ", ".join([f"{_DEVICE_NAMES[i]}={lo[i]._value_}" for i in idx])


def _refuse(prev: GlobalState, command: Command, why: str) -> Decision:
    return Decision(prev, f"{command._value_} refused: {why}", command, False)


def _go(nxt: GlobalState, reason: str, command: Command | None, by_command: bool = False) -> Decision:
    """A transition; a command present but not the cause is reported as pre-empted."""
    if command is None:
        return Decision(nxt, reason, None, None)
    if by_command:
        return Decision(nxt, reason, command, True)
    return Decision(nxt, f"{reason} ({command._value_} pre-empted)", command, False)


_STAY: Mapping[GlobalState, Decision] = {s: Decision(s, "", None, None) for s in GlobalState}
_ALL = (0, 1, 2)
_START_IDX = tuple(DEVICES.index(d) for d in START_DEVICES)


def _as_tuple(data: Any, what: str) -> tuple[Any, ...]:
    if isinstance(data, tuple) and len(data) == 3:
        return data
    if isinstance(data, Mapping):
        return tuple(data[d] for d in DEVICES)
    raise ParameterError(f"{what} must be a mapping Device -> value or a 3-tuple in the order {[d.value for d in DEVICES]}")


def supervisor_transition(
    prev: GlobalState,
    local: Mapping[Device, LocalState] | tuple[LocalState, LocalState, LocalState],
    connected: Mapping[Device, bool] | tuple[bool, bool, bool],
    command: Command | None,
    elapsed: float,
    config: SupervisorConfig,
) -> Decision:
    """The central transition function F of eq. 3.8.

    ``prev`` is s_{t-1}; ``local`` and ``connected`` hold every device's reported local state
    and connectivity flag (a mapping keyed by :class:`Device`, or a 3-tuple in the order of
    :data:`DEVICES`; the local state of a disconnected device is ignored: it is stale);
    ``command`` the operator command of this tick or None; ``elapsed`` [s] the time since the
    supervisor entered ``prev`` (for the settle time and the timeouts). Pure and deterministic.
    """
    lo = local if type(local) is tuple else _as_tuple(local, "local")
    co = connected if type(connected) is tuple else _as_tuple(connected, "connected")
    # -- 1. stop: reachable from every state, left only by reset ----------------------------
    if command is _C_stop:
        return Decision(_G_stop, "stop command", command, True)
    if prev is _G_stop:
        if command is _C_reset:
            return Decision(_G_standby, "reset after stop", command, True)
        if command is not None:
            return _refuse(prev, command, "stop is left only by reset")
        return _STAY[prev]
    settling = elapsed < config.settle_time
    # A device in local stop (its e-stop) stops the system. Right after entering standby (a
    # reset) the devices may still report the stop they were asked for: they get settle_time
    # to leave it; a fresh e-stop in that window reaches the global state settle_time late,
    # while the device itself is already stopped and the others hold in standby.
    if _L_stop in lo and not (prev is _G_standby and settling):
        stopped = [i for i in _ALL if co[i] and lo[i] is _L_stop]
        if stopped:
            return _go(_G_stop, f"{_names(stopped)} reports stop", command)

    # -- 2. offline and idle: no control output ---------------------------------------------
    if prev is _G_offline:
        if command is _C_start:
            return Decision(_G_idle, "start command", command, True)
        if command is not None:
            return _refuse(prev, command, "system offline: only start (or stop)")
        return _STAY[prev]

    errors = [i for i in _ALL if co[i] and lo[i] is _L_error] if _L_error in lo else []
    if prev is _G_idle:
        if command is None:
            return _STAY[prev]
        if command is _C_shutdown:
            return Decision(_G_offline, "shutdown command", command, True)
        if command is _C_standby:
            missing = [i for i in _START_IDX if not co[i]]
            if missing:
                return _refuse(prev, command, f"{_names(missing)} not connected")
            if errors:
                return _refuse(prev, command, f"{_names(errors)} in error")
            return Decision(_G_standby, "standby command (operator and avatar connected)", command, True)
        if command is _C_handshake:
            return _enter_handshake(prev, command, co, errors)
        return _refuse(prev, command, "not available in idle")

    # -- 3. dropouts and faults in the running states ---------------------------------------
    if prev is _G_standby:
        if not (co[_OP] and co[_AV]):
            missing = [i for i in _START_IDX if not co[i]]
            return _go(_G_idle, f"dropout: {_names(missing)} disconnected", command)
    elif prev is _G_home:
        if not co[_AV]:
            return _go(_G_standby, "dropout: avatar disconnected during home", command)
    elif not (co[0] and co[1] and co[2]):  # handshake, awaiting_engagement, engaged, pause
        missing = [i for i in _ALL if not co[i]]
        return _go(_G_standby, f"dropout: {_names(missing)} disconnected", command)
    if errors and prev is not _G_standby:
        return _go(_G_standby, f"{_names(errors)} in error", command)

    # -- 4. operator commands ----------------------------------------------------------------
    if command is not None:
        return _command(prev, lo, co, command, errors, config)

    if settling or prev is _G_standby:
        return _STAY[prev]

    # -- 5. after the settle time: follow checks, timeouts, automatic progress ---------------
    if prev is _G_handshake:
        lagging = [i for i in _ALL if lo[i] is not _L_handshake and lo[i] is not _L_awaiting_engagement]
        if lagging:
            return _go(_G_standby, f"handshake rejected: {_states(lagging, lo)}", None)
        if elapsed > config.handshake_timeout:
            return _go(_G_standby, f"handshake timed out after {config.handshake_timeout:g} s", None)
        if all(lo[i] is _L_awaiting_engagement for i in config.handshake_index):
            return _go(_G_awaiting_engagement, f"handshake pose reached by {_names(config.handshake_index)}", None)
        return _STAY[prev]
    if prev is _G_awaiting_engagement:
        off = [i for i in _ALL if lo[i] is not _L_awaiting_engagement]
        if not off:
            return _STAY[prev]
        if all(i in config.handshake_index and lo[i] is _L_handshake for i in off):
            return _go(_G_handshake, f"deviation: {_names(off)} left the handshake pose", None)
        return _go(_G_standby, f"left awaiting_engagement: {_states(off, lo)}", None)
    if prev is _G_engaged:
        off = [i for i in _ALL if lo[i] is not _L_engaged]
        if not off:
            return _STAY[prev]
        # a device that refused engagement is still in awaiting_engagement: settle back there;
        # devices that did engage return to it (or re-align if they left the origin pose)
        if all(lo[i] is _L_awaiting_engagement for i in off):
            return _go(_G_awaiting_engagement, f"settled back: engaged rejected by {_states(off, lo)}", None)
        return _go(_G_standby, f"settled back: engaged rejected by {_states(off, lo)}", None)
    if prev is _G_pause:
        off = [i for i in _ALL if lo[i] is not _L_pause]
        if off:
            return _go(_G_standby, f"settled back: pause not held by {_states(off, lo)}", None)
        return _STAY[prev]
    # home
    off = [i for i in _ALL if co[i] and lo[i] is not _L_home and lo[i] is not _L_awaiting_engagement]
    if off:
        return _go(_G_standby, f"home rejected: {_states(off, lo)}", None)
    if elapsed > config.home_timeout:
        return _go(_G_standby, f"home timed out after {config.home_timeout:g} s", None)
    if co[0] and co[1] and co[2] and all(lo[i] is _L_awaiting_engagement for i in config.handshake_index):
        return _go(_G_awaiting_engagement, f"home pose reached by {_names(config.handshake_index)}", None)
    return _STAY[prev]


def _enter_handshake(prev: GlobalState, command: Command, co: tuple[bool, ...], errors: list[int]) -> Decision:
    # the handshake aligns every device, and every session state needs all of them, so all
    # three must be connected (operator and avatar are the minimum named in 3.5.1)
    missing = [i for i in _ALL if not co[i]]
    if missing:
        return _refuse(prev, command, f"{_names(missing)} not connected")
    if errors:
        return _refuse(prev, command, f"{_names(errors)} in error")
    return Decision(_G_handshake, "handshake command (all devices connected)", command, True)


def _command(
    prev: GlobalState,
    lo: tuple[LocalState, ...],
    co: tuple[bool, ...],
    command: Command,
    errors: list[int],
    config: SupervisorConfig,
) -> Decision:
    if command is _C_standby:
        if prev is _G_standby:
            return _refuse(prev, command, "already in standby")
        return Decision(_G_standby, "standby command", command, True)
    if command is _C_shutdown:
        if prev is _G_standby:
            return Decision(_G_offline, "shutdown command", command, True)
        return _refuse(prev, command, "shutdown only from idle or standby")
    if command is _C_handshake:
        if prev is _G_standby or prev is _G_awaiting_engagement:
            return _enter_handshake(prev, command, co, errors)
        return _refuse(prev, command, "handshake only from idle, standby or awaiting_engagement")
    if command is _C_home:
        if prev in (_G_standby, _G_awaiting_engagement, _G_engaged, _G_pause):
            if not co[_AV]:
                return _refuse(prev, command, "avatar not connected")
            if errors:
                return _refuse(prev, command, f"{_names(errors)} in error")
            return Decision(_G_home, "home command", command, True)
        return _refuse(prev, command, f"home not available in {prev._value_}")
    if command is _C_engage:
        if prev is not _G_awaiting_engagement:
            return _refuse(prev, command, "engage only from awaiting_engagement")
        missing = [i for i in _ALL if not co[i]]
        if missing:  # unreachable after the dropout rule; kept so the guard reads complete
            return _refuse(prev, command, f"{_names(missing)} not connected")
        off = [i for i in _ALL if lo[i] is not _L_awaiting_engagement]
        if off:
            return _refuse(prev, command, f"not all devices at origin: {_states(off, lo)}")
        return Decision(_G_engaged, "engage command (all devices connected, handshake done)", command, True)
    if command is _C_pause:
        if prev is _G_engaged:
            return Decision(_G_pause, "pause command", command, True)
        return _refuse(prev, command, "pause only from engaged")
    if command is _C_resume:
        if prev is not _G_pause:
            return _refuse(prev, command, "resume only from pause")
        if not config.allow_resume_from_pause:
            return _refuse(prev, command, "resume from pause disabled (allow_resume_from_pause = false)")
        missing = [i for i in _ALL if not co[i]]
        if missing:  # unreachable after the dropout rule
            return _refuse(prev, command, f"{_names(missing)} not connected")
        off = [i for i in _ALL if lo[i] is not _L_pause]
        if off:
            return _refuse(prev, command, f"not all devices holding in pause: {_states(off, lo)}")
        return Decision(_G_engaged, "resume command (all devices connected and holding)", command, True)
    if command is _C_start:
        return _refuse(prev, command, "system already running")
    # reset outside stop
    return _refuse(prev, command, "reset only leaves stop")


# --------------------------------------------------------------------------------------------
# the device-local transition function
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class DeviceInputs:
    """What a device's state thread sees at one tick.

    ``requested``: the latest global state received from the supervisor (None: no message
    yet). ``peer_connected``: the watchdog on the supervisor link is alive. ``fault``: driver
    error / local watchdog / reflex. ``estop``: the device's emergency stop is active.
    ``at_origin`` / ``at_home``: the device reports its handshake (origin) / home pose reached
    — default False, so a device that never reports never completes a handshake; the
    operator interface, which has no pose, passes True; a device that reached home reports
    at_origin (the home pose is an engagement origin). ``permit_engage``: a local veto on
    engagement (e.g. handle not released, excessive force)."""

    requested: GlobalState | None
    peer_connected: bool = True
    fault: bool = False
    estop: bool = False
    at_origin: bool = False
    at_home: bool = False
    permit_engage: bool = True


class LocalDecision(NamedTuple):
    """Result of :func:`device_transition`; ``rejected`` names a refused request."""

    next: LocalState
    reason: str
    rejected: GlobalState | None = None


#: Local moves a device makes when the supervisor requests them (beyond the autonomous ones).
_REQUEST_EDGES: Mapping[LocalState, frozenset[LocalState]] = {
    _L_idle: frozenset({_L_standby, _L_handshake, _L_offline}),
    _L_standby: frozenset({_L_idle, _L_handshake, _L_home, _L_offline}),
    _L_handshake: frozenset({_L_standby}),
    _L_awaiting_engagement: frozenset(
        {_L_engaged, _L_handshake, _L_standby, _L_home}
    ),
    _L_engaged: frozenset(
        {_L_pause, _L_standby, _L_home, _L_awaiting_engagement}
    ),
    _L_pause: frozenset({_L_engaged, _L_standby, _L_home}),
    _L_home: frozenset({_L_standby}),
    _L_offline: frozenset(),
}

#: Local states in which the device moves or executes operator commands.
_ACTIVE_LOCAL: frozenset[LocalState] = frozenset(
    {
        _L_handshake,
        _L_awaiting_engagement,
        _L_engaged,
        _L_pause,
        _L_home,
    }
)

_NO_CHANGE: dict[LocalState, LocalDecision] = {s: LocalDecision(s, "") for s in LocalState}


def device_transition(current: LocalState, inputs: DeviceInputs) -> LocalDecision:
    """One tick of a device-local state machine (3.5.1). Pure and deterministic.

    Local safety first (e-stop, fault, loss of the peer), then autonomous progress (origin
    / home pose reached, origin left), then the requested global state if the move is
    allowed and safe; otherwise the request is rejected (the device stays, or leaves operator
    authority for standby)."""
    req = inputs.requested
    # -- local safety ------------------------------------------------------------------------
    if inputs.estop:
        if current is _L_stop:
            return _NO_CHANGE[current]
        return LocalDecision(_L_stop, "emergency stop")
    if current is _L_stop:
        if req is _G_standby and not inputs.fault:
            return LocalDecision(_L_standby, "reset: standby requested, e-stop released")
        return _NO_CHANGE[current]
    if inputs.fault:
        if current is _L_error:
            return _NO_CHANGE[current]
        return LocalDecision(_L_error, "fault")
    if current is _L_error:
        if req in (_G_standby, _G_idle):
            return LocalDecision(LocalState(req.value), f"fault cleared, {req.value} requested")
        return _NO_CHANGE[current]
    if req is _G_stop:
        return LocalDecision(_L_stop, "stop requested")
    if not inputs.peer_connected:
        if current in _ACTIVE_LOCAL:
            return LocalDecision(_L_standby, "peer lost: safe hold")
        return _NO_CHANGE[current]
    if current is _L_offline:
        if req is _G_offline:
            return _NO_CHANGE[current]
        return LocalDecision(_L_idle, "device started")
    # -- autonomous progress -----------------------------------------------------------------
    if current is _L_handshake and req in (None, _G_handshake, _G_awaiting_engagement):
        if inputs.at_origin:
            return LocalDecision(_L_awaiting_engagement, "origin pose reached")
        return _NO_CHANGE[current]
    if current is _L_home and req in (None, _G_home, _G_awaiting_engagement):
        if inputs.at_home:
            return LocalDecision(_L_awaiting_engagement, "home pose reached")
        return _NO_CHANGE[current]
    if current is _L_awaiting_engagement and not inputs.at_origin:
        # local awaiting_engagement always means "at the origin pose as of this tick"
        if req is None or req is _G_awaiting_engagement:
            return LocalDecision(_L_handshake, "origin pose left: re-aligning")
        if req is _G_engaged:
            return LocalDecision(_L_handshake, "engaged rejected (not at the origin pose): re-aligning", req)
        if req is _G_handshake:
            return LocalDecision(_L_handshake, "handshake requested away from the origin pose")
    elif current is _L_awaiting_engagement and (
        (req is _G_handshake and inputs.at_origin) or (req is _G_home and inputs.at_home)
    ):
        # already at the pose the request would move to: the report stands until the
        # supervisor's progress rule moves on (no handshake/home <-> awaiting chatter)
        return _NO_CHANGE[current]
    if req is None:
        return _NO_CHANGE[current]
    # -- follow the request ------------------------------------------------------------------
    target = LocalState(req.value)
    if target is current:
        return _NO_CHANGE[current]
    if current is _L_engaged and target is _L_awaiting_engagement and not inputs.at_origin:
        # settle-back after another device refused engagement, but this one has moved
        return LocalDecision(_L_handshake, "awaiting_engagement requested away from the origin pose: re-aligning")
    if target in _REQUEST_EDGES[current]:
        veto = _guard(current, target, inputs)
        if veto is None:
            return LocalDecision(target, f"{req.value} requested")
        return _reject(current, req, veto)
    if target in (_L_idle, _L_offline, _L_standby) and current is not _L_standby:
        # not a single step from here: the safe first step towards it
        return LocalDecision(_L_standby, f"{req.value} requested: via standby")
    return _reject(current, req, f"{current.value} -> {target.value} not allowed")


def _guard(current: LocalState, target: LocalState, inputs: DeviceInputs) -> str | None:
    if target is _L_engaged:
        if not inputs.permit_engage:
            return "local veto on engagement"
        if current is _L_awaiting_engagement and not inputs.at_origin:
            return "not at the origin pose"
    if target is _L_awaiting_engagement and not inputs.at_origin:
        return "not at the origin pose"
    return None


def _reject(current: LocalState, req: GlobalState, why: str) -> LocalDecision:
    if current in (_L_engaged, _L_pause):
        # the supervisor no longer wants the current operator-control state: leave it
        return LocalDecision(_L_standby, f"{req.value} rejected ({why}): safe hold", req)
    return LocalDecision(current, f"{req.value} rejected ({why})", req)


# --------------------------------------------------------------------------------------------
# stateful wrappers
# --------------------------------------------------------------------------------------------


def _time(t: Any, last: float | None, who: str) -> float:
    t = require_finite(f"{who}.update t", t)
    if last is not None and t < last:
        raise ParameterError(f"{who}.update t = {t} s is earlier than the previous update at {last} s")
    return t


def _coerce_mapping(data: Any, kind: str, convert: Any) -> tuple[Any, Any, Any]:
    """A mapping device -> value (keys Device or their names), or a 3-tuple in DEVICES
    order, as a tuple in DEVICES order with converted values."""
    if isinstance(data, tuple):
        if len(data) != 3:
            raise ParameterError(f"{kind} as a tuple needs 3 values in the order {list(_DEVICE_NAMES)}, got {len(data)}")
        return (convert(DEVICES[0], data[0]), convert(DEVICES[1], data[1]), convert(DEVICES[2], data[2]))
    if not isinstance(data, Mapping):
        raise ParameterError(f"{kind} must be a mapping of device -> value, got {type(data).__name__}")
    out: list[Any] = [_MISSING, _MISSING, _MISSING]
    for key, value in data.items():
        # identity first: hashing an Enum member costs a Python-level call
        if key is DEVICES[0] or key == "operator":
            i = 0
        elif key is DEVICES[1] or key == "avatar":
            i = 1
        elif key is DEVICES[2] or key == "haptic":
            i = 2
        else:
            raise ParameterError(f"{kind}: unknown device {key!r}; allowed: {list(_DEVICE_NAMES)}")
        out[i] = convert(DEVICES[i], value)
    missing = [_DEVICE_NAMES[i] for i in range(3) if out[i] is _MISSING]
    if missing:
        raise ParameterError(f"{kind}: missing device(s) {missing}")
    return (out[0], out[1], out[2])


_MISSING = object()


def _to_local(dev: Device, value: Any) -> LocalState:
    if type(value) is LocalState:
        return value
    try:
        return LocalState(value)
    except ValueError as exc:
        raise ParameterError(
            f"local state of {dev.value} = {value!r} is not one of {[s.value for s in LocalState]}"
        ) from exc


def _to_flag(dev: Device, value: Any) -> bool:
    if value is True or value is False:
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    raise ParameterError(f"connected[{dev.value}] must be a bool, got {value!r}")


class Supervisor:
    """The central state machine: keeps s_t, the time it was entered and the records.

    ``update(local, connected, command, t)`` applies :func:`supervisor_transition` once
    (call it at ``config.update_rate_hz``) and returns the new global state, which the
    runtime broadcasts to the devices as their requested state."""

    def __init__(self, config: SupervisorConfig | None = None, initial: GlobalState = GlobalState.offline) -> None:
        self.config = config if config is not None else SupervisorConfig.from_config()
        self._state = GlobalState(initial)
        self._entered_at: float | None = None
        self._last_t: float | None = None
        self._records: list[TransitionRecord] = []
        self._unread = 0

    @property
    def state(self) -> GlobalState:
        return self._state

    @property
    def entered_at(self) -> float | None:
        """Time [s] the current state was entered (None before the first update)."""
        return self._entered_at

    @property
    def records(self) -> tuple[TransitionRecord, ...]:
        """Every transition, refused command and pre-empted command so far."""
        return tuple(self._records)

    def pop_records(self) -> list[TransitionRecord]:
        """Records added since the last call (for streaming into the JSONL log)."""
        new = self._records[len(self._records) - self._unread :] if self._unread else []
        self._unread = 0
        return list(new)

    def update(
        self,
        local: Mapping[Device | str, LocalState | str] | tuple[LocalState, LocalState, LocalState],
        connected: Mapping[Device | str, bool] | tuple[bool, bool, bool],
        command: Command | str | None,
        t: float,
    ) -> GlobalState:
        """One supervisor tick at time ``t`` [s]; returns s_t. ``local`` / ``connected``: a
        mapping keyed by :class:`Device` (or its name) or a 3-tuple in :data:`DEVICES` order."""
        t = _time(t, self._last_t, "Supervisor")
        loc = _coerce_mapping(local, "local", _to_local)
        con = _coerce_mapping(connected, "connected", _to_flag)
        if command is not None:
            try:
                command = Command(command)
            except ValueError as exc:
                raise ParameterError(
                    f"command = {command!r} is not one of {[c.value for c in Command]}"
                ) from exc
        if self._entered_at is None:
            self._entered_at = t
        self._last_t = t
        decision = supervisor_transition(self._state, loc, con, command, t - self._entered_at, self.config)
        if decision.next is not self._state or decision.command is not None:
            self._records.append(
                TransitionRecord(
                    t=t,
                    machine="supervisor",
                    prev=self._state.value,
                    next=decision.next.value,
                    reason=decision.reason or "no change",
                    command=decision.command.value if decision.command is not None else None,
                    accepted=decision.accepted,
                )
            )
            self._unread += 1
        if decision.next is not self._state:
            self._state = decision.next
            self._entered_at = t
        return self._state


class DeviceStateMachine:
    """A device's local state machine (3.1.1 state thread): ``update(inputs, t)`` applies
    :func:`device_transition` and records transitions and (first occurrences of) rejected
    requests."""

    def __init__(self, device: Device | str, initial: LocalState = LocalState.offline) -> None:
        try:
            self.device = Device(device)
        except ValueError as exc:
            raise ParameterError(f"device = {device!r} is not one of {[d.value for d in DEVICES]}") from exc
        self._state = LocalState(initial)
        self._last_t: float | None = None
        self._records: list[TransitionRecord] = []
        self._unread = 0
        self._last_rejection: tuple[LocalState, GlobalState, str] | None = None

    @property
    def state(self) -> LocalState:
        return self._state

    @property
    def records(self) -> tuple[TransitionRecord, ...]:
        return tuple(self._records)

    def pop_records(self) -> list[TransitionRecord]:
        """Records added since the last call."""
        new = self._records[len(self._records) - self._unread :] if self._unread else []
        self._unread = 0
        return list(new)

    def update(self, inputs: DeviceInputs, t: float) -> LocalState:
        """One state-thread tick at time ``t`` [s]; returns the new local state."""
        if not isinstance(inputs, DeviceInputs):
            raise ParameterError(f"inputs must be DeviceInputs, got {type(inputs).__name__}")
        if inputs.requested is not None and not isinstance(inputs.requested, GlobalState):
            try:
                inputs = dataclasses.replace(inputs, requested=GlobalState(inputs.requested))
            except ValueError as exc:
                raise ParameterError(
                    f"requested = {inputs.requested!r} is not one of {[s.value for s in GlobalState]}"
                ) from exc
        t = _time(t, self._last_t, f"DeviceStateMachine[{self.device.value}]")
        self._last_t = t
        d = device_transition(self._state, inputs)
        requested = inputs.requested.value if inputs.requested is not None else None
        if d.rejected is not None:
            key = (self._state, d.rejected, d.reason)
            if key != self._last_rejection or d.next is not self._state:
                self._append(t, d, requested, accepted=False)
            self._last_rejection = key
        elif d.next is not self._state:
            self._append(t, d, requested, accepted=None)
        if d.next is not self._state:
            self._last_rejection = None if d.rejected is None else self._last_rejection
            self._state = d.next
        return self._state

    def _append(self, t: float, d: LocalDecision, requested: str | None, accepted: bool | None) -> None:
        self._records.append(
            TransitionRecord(
                t=t,
                machine=self.device.value,
                prev=self._state.value,
                next=d.next.value,
                reason=d.reason,
                accepted=accepted,
                requested=requested,
            )
        )
        self._unread += 1

