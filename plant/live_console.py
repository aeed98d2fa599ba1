"""The operator console (thesis 3.1.4, 3.2): a terminal interface that shows the global state,
the devices, gauges and the active cues, and sends operator commands.

It is a device like the others (its own local state machine, ``device_status``, the
three threads); its "control" thread is the interface loop at 20 Hz:

- **status line**: global and local states, link health, trial time, distance to target,
  contact force, TCP speed, insertion depth, parameters in force, active cues. On a terminal
  it is redrawn in place; headless (no TTY: logs, CI) one line every
  ``operator.status_interval_s``.
- **keys** (terminal only): ``s`` start, ``b`` standby, ``h`` handshake, ``e`` engage,
  ``p`` pause, ``r`` resume, ``o`` home, ``x`` stop, ``R`` reset, ``c`` clutch, ``n`` nudge
  (the ``distance`` cue), ``q`` quit.
- **script** ``operator.script = "trial"``: the experiment protocol an experimenter would
  follow — start, standby, handshake, engage; when the central controller reports the trial
  done, home; at awaiting_engagement after the last trial, stop; then the console asks for
  the run to end. A dropout during the trial (global state back to standby) re-runs the
  handshake and re-engages (the trial clock resumes), up to ``operator.max_recoveries`` times,
  then stops. A step whose command does not take effect within ``operator.step_timeout_s``
  stops the run.

A command is sent for :data:`COMMAND_REPEAT_S` with one ``command_id`` (the central controller
acts on each id once), then the console sends ``none``.
"""

from __future__ import annotations

import math
import os
import select
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from .comms import DeviceType, Message
from .live import LiveConfig, LiveDevice, LogClock
from .state_machines import Device, GlobalState

__all__ = ["OperatorConsole", "status_line", "KEYS", "COMMAND_REPEAT_S"]

#: a command is repeated this long (latest wins over a lossy link), then "none" [s]
COMMAND_REPEAT_S = 0.5

KEYS: dict[str, str] = {"s": "start", "b": "standby", "h": "handshake", "e": "engage", "p": "pause", "r": "resume",
                        "o": "home", "x": "stop", "R": "reset", "c": "clutch", "n": "nudge"}


def status_line(t: float, global_state: str, devices: dict[str, str], links: dict[str, Any], status: dict[str, Any] | None,
                assist: dict[str, float] | None, cues: list[str]) -> str:
    """One status line (pure, for the console and its tests)."""
    dev = " ".join(f"{k[:2]}={v}" for k, v in devices.items())
    link = " ".join(f"{k[:2]}:{'ok' if v.alive else 'LOST'}/{v.rate_hz:.0f}Hz/{100 * v.recent_loss_fraction:.0f}%"
                    for k, v in links.items())
    parts = [f"[{t:8.2f}s] {global_state:<19s} | {dev} | {link}"]
    if status is not None:
        parts.append(f"trial {status['trial_index']} {status['trial_time']:5.1f}/{status['trial_duration']:.0f}s"
                     f"{' DONE' if status['trial_done'] else ''}{' SUCCESS' if status['success'] else ''}")
        d = status["distance"]
        parts.append(f"dist {'-' if d >= 100.0 else f'{1000 * d:.0f}mm'} F {status['contact_force']:.1f}N "
                     f"v {status['tcp_speed']:.3f}m/s depth {1000 * status['insertion_depth']:.1f}mm")
    if assist is not None:
        parts.append(f"s_g {assist['guidance_scale']:.2f} s_ws {assist['workspace_scale']:.2f} "
                     f"s_hap {assist['haptic_resistance_scale']:.2f} ins {assist['insertion_helper_gain']:.2f}")
    parts.append("cues: " + (",".join(cues) if cues else "-"))
    return " | ".join(parts)


class OperatorConsole(LiveDevice):
    """The console process (module docstring). ``stream``: where the status goes (stdout)."""

    device = Device.operator
    device_type = DeviceType.operator

    def __init__(self, config: LiveConfig, *, out: str | Path | None, clock: LogClock, key: bytes | None = None,
                 endpoint: Any = None, stream: TextIO | None = None, interactive: bool | None = None,
                 overwrite: bool = False) -> None:
        s = config.operator
        from .live import DeviceRates

        super().__init__("operator", config, DeviceRates(100.0, 100.0, 20.0), out=out, clock=clock, key=key,
                         endpoint=endpoint, overwrite=overwrite)
        self.settings = s
        self.stream = stream if stream is not None else sys.stdout
        self.interactive = (sys.stdin.isatty() and self.stream.isatty()) if interactive is None else interactive
        self._command = "none"
        self._command_id = 0
        self._command_cues: tuple[str, ...] = ()
        self._command_at = -math.inf
        self.sent: list[tuple[float, str]] = []
        self.done = False
        self.outcome = ""
        self._started_at = time.monotonic()
        self._last_status_print = -math.inf
        self._recoveries = 0
        self._step: tuple[str, str, float] | None = None  # (command, state it was sent in, when)
        self._was_engaged = False
        self._give_up = False
        self._last_send = -math.inf
        self._tty_state: Any = None

    def at_home(self) -> bool:
        return True  # the console has no pose: it is wherever home is

    # -- commands -------------------------------------------------------------------------------------
    def command(self, name: str, cues: tuple[str, ...] = ()) -> None:
        """Send an operator command (one new command_id)."""
        with self.lock:
            self._command_id += 1
            self._command, self._command_cues = name, tuple(cues)
            self._command_at = time.monotonic()
        self.sent.append((self.clock.t(), name))
        self.note("command", command=name, command_id=self._command_id, cues=list(cues))

    def data_tick(self, now: float, due: int) -> None:
        with self.lock:
            name, cid, cues, at = self._command, self._command_id, self._command_cues, self._command_at
        if now - at > COMMAND_REPEAT_S and name != "none":
            with self.lock:
                self._command_id += 1
                self._command, self._command_cues = "none", ()
                name, cid, cues = "none", self._command_id, ()
        self.endpoint.publish(Message("operator_command", DeviceType.operator, self.machine.state, time.time(),
                                      {"command": name, "command_id": cid, "cues": list(cues)}))

    # -- what the console knows ----------------------------------------------------------------------------
    def global_state(self) -> GlobalState | None:
        r = self.endpoint.latest("central", "central_state")
        if r is None or not self.endpoint.peer_alive("central"):
            return None
        try:
            return GlobalState(r.device_state.value)
        except ValueError:
            return None

    def task_status(self) -> dict[str, Any] | None:
        r = self.endpoint.latest("central", "task_status")
        return None if r is None else dict(r.payload)

    def render_status(self) -> str:
        ep = self.endpoint
        g = self.global_state()
        devices = {"operator": self.machine.state.value}
        links = {"central": ep.peer_status("central")}
        a = ep.latest("central", "assist_params")
        c = ep.latest("central", "cues")
        return status_line(self.clock.t(), g.value if g is not None else "(no central)", devices, links, self.task_status(),
                           dict(a.payload) if a is not None else None, list(c.payload["active"]) if c is not None else [])

    # -- the interface loop ------------------------------------------------------------------------------------
    def control_tick(self, now: float, due: int) -> None:
        if self.interactive:
            self._keys()
        if self.settings.script == "trial" and not self.done:
            self._script(now)
        if self.interactive:
            self.stream.write("\r" + self.render_status()[:200].ljust(200))
            self.stream.flush()
        elif now - self._last_status_print >= self.settings.status_interval_s:
            self._last_status_print = now
            print(self.render_status(), file=self.stream, flush=True)

    def _keys(self) -> None:
        try:
            ready, _, _ = select.select([sys.stdin], [], [], 0.0)
        except (OSError, ValueError):
            return
        if not ready:
            return
        ch = os.read(sys.stdin.fileno(), 1).decode(errors="ignore")
        if ch == "q":
            self.finish("quit by the operator")
        elif ch == "n":
            self.command("nudge", ("distance",))
        elif ch in KEYS:
            self.command(KEYS[ch])

    def finish(self, outcome: str) -> None:
        self.done = True
        self.outcome = outcome
        self.note("console finished", outcome=outcome)
        self.request_shutdown()

    def _send_step(self, name: str, state: GlobalState) -> None:
        """Send ``name`` for the protocol, re-sending every 2 s while the state stays."""
        now = time.monotonic()
        if self._step is not None and self._step[0] == name and self._step[1] == state.value:
            if now - self._step[2] > self.settings.step_timeout_s:
                self.note("protocol step timed out", command=name, state=state.value)
                self._step = None
                self.command("stop")
                self._give_up = True
                return
            if now - self._last_send < 2.0:
                return
        elif self._step is None or self._step[0] != name or self._step[1] != state.value:
            self._step = (name, state.value, now)
        self._last_send = now
        self.command(name)

    def _script(self, now: float) -> None:
        g = self.global_state()
        if g is None:
            return
        st = self.task_status() or {}
        trial_done = bool(st.get("trial_done", False))
        index = int(st.get("trial_index", 0))
        completed = index if trial_done else max(0, index - 1)
        more = completed < self.settings.trials
        if self._give_up:
            if g is GlobalState.stop:
                self.finish("stopped after a protocol step timed out")
            elif g is not GlobalState.stop:
                self._send_step("stop", g)
            return
        if now - self._started_at > self.settings.max_run_s and g is not GlobalState.stop:
            self.note("run time limit reached", max_run_s=self.settings.max_run_s)
            self._give_up = True
            return
        if g is GlobalState.engaged:
            self._was_engaged = True
        elif self._was_engaged and g in (GlobalState.standby, GlobalState.idle) and not trial_done:
            self._was_engaged = False
            self._recoveries += 1
            self.note("dropout during the trial", state=g.value, recoveries=self._recoveries)
            if self._recoveries > self.settings.max_recoveries:
                self._give_up = True
                return
        if g is GlobalState.offline:
            self._send_step("start", g)
        elif g is GlobalState.idle:
            self._send_step("standby", g)
        elif g is GlobalState.standby:
            self._send_step("handshake" if more else "stop", g)
        elif g is GlobalState.awaiting_engagement:
            self._send_step("engage" if more else "stop", g)
        elif g is GlobalState.engaged:
            if trial_done:
                self._send_step("home", g)
        elif g is GlobalState.pause:
            self._send_step("resume", g)
        elif g is GlobalState.stop:
            self.finish("protocol complete" if not more else "stopped")
        # handshake, home: the system moves on its own

    # -- lifecycle ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        if self.interactive:
            import termios
            import tty

            try:
                self._tty_state = termios.tcgetattr(sys.stdin.fileno())
                tty.setcbreak(sys.stdin.fileno())
            except termios.error:
                self.interactive = False
        super().start()

    def before_stop(self) -> None:
        if self._tty_state is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._tty_state)
            self.stream.write("\n")
        try:
            print(self.render_status(), file=self.stream, flush=True)
        except Exception:  # noqa: BLE001 - a closed stream must not block the shutdown
            pass

    def stats(self) -> dict[str, Any]:
        out = super().stats()
        out.update(commands=self.sent, outcome=self.outcome, recoveries=self._recoveries)
        return out

