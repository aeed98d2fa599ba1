"""``teleonudge live`` (the whole live set on one machine) and ``teleonudge device NAME`` (one
process: ``central``, ``avatar``, ``haptic`` or ``operator``).

``teleonudge live [--config lab.toml] --out DIR`` starts the four processes as separate OS
processes (central first), each with the same config, log directory and epoch, and waits:
until the operator console's protocol has finished (``operator.script = "trial"``), until
Ctrl-C, or until ``--timeout``. Then every process gets SIGINT and shuts down in order — the
devices hold, the central controller broadcasts ``stop`` and writes ``summary.json``, every
log is flushed — and a process still alive after ``live.shutdown_grace_s`` is killed.
Per-process statistics (thread periods, comms counters, setpoint journal, safe holds) land in
``DIR/<name>_stats.json``, the launcher's view in ``DIR/live_summary.json``.

The recommender is built here with :func:`teleonudge.studies.recommenders.make_recommender`
(imported inside the command, as ``teleonudge plant run`` does): the plant itself never
imports the recommender rooms.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

DEVICE_CHOICES = ("central", "avatar", "haptic", "operator")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("live", help="run the live plant: central + avatar + haptic + operator as separate processes",
                       description=__doc__.split("\n\n")[1])
    p.add_argument("--config", default=None, help="live config TOML (default: the packaged configs/plant/live.toml)")
    p.add_argument("--out", required=True, help="log directory (created)")
    p.add_argument("--overwrite", action="store_true", help="replace logs in --out")
    p.add_argument("--timeout", type=float, default=None, help="stop everything after this many seconds")
    p.add_argument("--devices", default=",".join(DEVICE_CHOICES),
                   help="comma-separated subset to start here (the others run elsewhere)")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON")
    p.set_defaults(func=_live)
    d = sub.add_parser("device", help="run one live process (central, avatar, haptic or operator)",
                       description="Run one process of the live plant until SIGINT/SIGTERM (or, for the operator "
                                   "console with a script, until the protocol is done).")
    d.add_argument("name", choices=DEVICE_CHOICES)
    d.add_argument("--config", default=None, help="live config TOML (default: packaged)")
    d.add_argument("--out", default=None, help="log directory (no logs without it)")
    d.add_argument("--overwrite", action="store_true")
    d.add_argument("--epoch", type=float, default=None, help="wall-clock time [s] the log times count from (default: now)")
    d.add_argument("--log-level", default="INFO")
    d.set_defaults(func=_device)


# --------------------------------------------------------------------------------------------
# one process
# --------------------------------------------------------------------------------------------


def _setup_logging(name: str, out: str | None, level: str) -> None:
    root = logging.getLogger()
    root.setLevel(getattr(logging, level.upper(), logging.INFO))
    fmt = logging.Formatter(f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s")
    err = logging.StreamHandler(sys.stderr)
    err.setLevel(logging.WARNING)
    err.setFormatter(fmt)
    root.addHandler(err)
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        fh = logging.FileHandler(Path(out) / f"{name}.log")
        fh.setFormatter(fmt)
        root.addHandler(fh)


def build_process(name: str, config: Any, *, out: str | None, clock: Any, overwrite: bool = False) -> Any:
    """The process object for ``name`` (central builds its recommender from the config)."""
    from teleonudge.plant.live import load_key_for

    key = load_key_for(config, name)
    if name == "central":
        import numpy as np

        from teleonudge.plant.live_central import CentralController
        from teleonudge.studies.recommenders import make_recommender

        c = config.central
        rec = make_recommender(c.recommender, np.random.default_rng([c.seed, 1]), prior=c.prior or None)
        return CentralController(config, out=out, clock=clock, recommender=rec, recommender_name=c.recommender, key=key,
                                 overwrite=overwrite)
    if name == "avatar":
        from teleonudge.plant.live_avatar import AvatarDevice

        backend = None
        if config.avatar.backend == "franka":
            from teleonudge.plant.hardware_franka import FrankaAvatarBackend

            backend = FrankaAvatarBackend.connect(config.avatar.franka_host)
        return AvatarDevice(config, out=out, clock=clock, backend=backend, key=key, overwrite=overwrite)
    if name == "haptic":
        from teleonudge.plant.live_haptic import HapticDevice

        backend = None
        if config.haptic.backend == "sigma7":
            from teleonudge.plant.hardware_sigma import SigmaHapticBackend

            backend = SigmaHapticBackend.connect(1.0 / config.haptic.rates.control_rate_hz)
        return HapticDevice(config, out=out, clock=clock, backend=backend, key=key, overwrite=overwrite)
    from teleonudge.plant.live_console import OperatorConsole

    return OperatorConsole(config, out=out, clock=clock, key=key, overwrite=overwrite)


def run_process(name: str, config_path: str | None, out: str | None, epoch: float | None, overwrite: bool = False,
                log_level: str = "INFO") -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering (AprilTag camera, head video) before mujoco loads
    from teleonudge.plant.live import LiveConfig, LogClock, configure_interpreter, install_signal_handlers

    _setup_logging(name, out, log_level)
    config = LiveConfig.load(config_path)
    unset = [k for k, v in SINGLE_THREADED_NUMERICS.items() if os.environ.get(k) != v and not k.startswith("OPENBLAS")]
    if unset:  # OpenBLAS is pinned at start (pin_numeric_threads); OpenMP/MKL pools only by the environment
        logging.getLogger(__name__).warning(
            "%s: %s not set to 1: numerical thread pools may spin and starve the real-time loops; start devices "
            "through 'teleonudge live' (it sets them) or export them", name, ", ".join(unset))
    configure_interpreter(config)
    proc = build_process(name, config, out=out, clock=LogClock(epoch), overwrite=overwrite)
    install_signal_handlers(proc.request_shutdown)
    proc.start()
    try:
        while not proc.wait(0.2):
            pass
    finally:
        stats = proc.stop()
        if out is not None:
            (Path(out) / f"{name}_stats.json").write_text(json.dumps(stats, indent=2, sort_keys=True, default=str) + "\n")
        # stopped and flushed: a second Ctrl-C (the terminal's and the launcher's) must not
        # kill the interpreter while it finalises
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    return 0


def _device(args: argparse.Namespace) -> int:
    return run_process(args.name, args.config, args.out, args.epoch, args.overwrite, args.log_level)


# --------------------------------------------------------------------------------------------
# the launcher
# --------------------------------------------------------------------------------------------


def device_command(name: str, config: str | None, out: str, epoch: float, overwrite: bool) -> list[str]:
    cmd = [sys.executable, "-m", "teleonudge.studies.cli", "device", name, "--out", out, "--epoch", repr(epoch)]
    if config is not None:
        cmd += ["--config", str(config)]
    if overwrite:
        cmd.append("--overwrite")
    return cmd


#: thread pools of the numerical libraries, pinned to one thread in the device processes: an
#: idle OpenBLAS/OpenMP worker spin-waits (sched_yield) for a while after each call, and under
#: the real-time process policy (``live.process_priority``) it held a core at 100 % and starved
#: the other devices for a whole 100 ms round-robin quantum -- past the teleop watchdog
#: (measured: one native thread of the haptic process at 99.9 % CPU, avatar stalls of 100-145 ms)
SINGLE_THREADED_NUMERICS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                            "NUMEXPR_NUM_THREADS": "1"}


def device_environment(env: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a device process: ``env`` (default: this process's) with the
    numerical libraries single-threaded (:data:`SINGLE_THREADED_NUMERICS`) unless set there."""
    out = dict(os.environ if env is None else env)
    for k, v in SINGLE_THREADED_NUMERICS.items():
        out.setdefault(k, v)
    return out


def launch(config: str | None, out: str | Path, *, devices: tuple[str, ...] = DEVICE_CHOICES, timeout: float | None = None,
           overwrite: bool = False, env: dict[str, str] | None = None, on_started: Any = None) -> dict[str, Any]:
    """Start ``devices`` as OS processes, wait (console done, Ctrl-C, ``timeout``, or a
    process's ``on_started(procs)`` hook returning), shut them down; returns the run summary.
    """
    from teleonudge.plant.live import LiveConfig

    cfg = LiveConfig.load(config)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    epoch = time.time()
    env = device_environment(env)
    order = [d for d in ("central", "avatar", "haptic", "operator") if d in devices]
    procs: dict[str, subprocess.Popen] = {}
    interrupted = False

    def on_sigint(signum: int, frame: Any) -> None:
        nonlocal interrupted
        interrupted = True

    old = signal.signal(signal.SIGINT, on_sigint)
    reason = "?"
    try:
        for name in order:
            stdout = None if (name == "operator" and sys.stdout.isatty()) else open(out / f"{name}.out", "w")
            procs[name] = subprocess.Popen(device_command(name, config, str(out), epoch, overwrite), env=env,
                                           stdout=stdout, stderr=subprocess.STDOUT if stdout is not None else None,
                                           stdin=None if name == "operator" else subprocess.DEVNULL)
        if on_started is not None:
            on_started(procs)
        t0 = time.monotonic()
        while True:
            if interrupted:
                reason = "interrupted (SIGINT)"
                break
            if "operator" in procs and procs["operator"].poll() is not None:
                reason = "operator console finished"
                break
            dead = [n for n, p in procs.items() if p.poll() is not None and n != "operator"]
            if dead and "operator" not in procs:
                reason = f"process(es) {dead} exited"
                break
            if timeout is not None and time.monotonic() - t0 > timeout:
                reason = "timeout"
                break
            time.sleep(0.1)
    finally:
        codes = shutdown(procs, cfg.live.shutdown_grace_s)
        signal.signal(signal.SIGINT, old)
    summary = {"reason": reason, "exit_codes": codes, "epoch": epoch, "out": str(out)}
    for name in order:
        p = out / f"{name}_stats.json"
        if p.is_file():
            summary[name] = json.loads(p.read_text())
    cs = out / "summary.json"
    if cs.is_file():
        summary["central_summary"] = json.loads(cs.read_text())
    (out / "live_summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True, default=str) + "\n")
    return summary


def shutdown(procs: dict[str, subprocess.Popen], grace: float) -> dict[str, int | None]:
    """SIGINT to every live process (console and devices first, central last so its stop
    broadcast reaches the devices), wait ``grace`` s each, then SIGKILL."""
    order = [n for n in ("operator", "haptic", "avatar", "central") if n in procs]
    for n in order:
        if procs[n].poll() is None:
            try:
                procs[n].send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass
    codes: dict[str, int | None] = {}
    for n in order:
        try:
            codes[n] = procs[n].wait(grace)
        except subprocess.TimeoutExpired:
            procs[n].kill()
            codes[n] = procs[n].wait(5.0)
            codes[n] = -9
    return codes


def _live(args: argparse.Namespace) -> int:
    devices = tuple(d.strip() for d in args.devices.split(",") if d.strip())
    bad = sorted(set(devices) - set(DEVICE_CHOICES))
    if bad:
        from teleonudge.models.config import ParameterError

        raise ParameterError(f"--devices: {bad} are not live processes; allowed: {list(DEVICE_CHOICES)}")
    summary = launch(args.config, args.out, devices=devices, timeout=args.timeout, overwrite=args.overwrite)
    cs = summary.get("central_summary", {})
    if args.json:
        print(json.dumps({k: summary[k] for k in ("reason", "exit_codes", "out")} | {"central": cs}, sort_keys=True, default=str))
    else:
        print(f"live run ended: {summary['reason']}; exit codes {summary['exit_codes']}")
        for k in ("success", "completion_time", "end_reason", "max_contact_force", "decisions", "fallbacks", "final_global_state"):
            if k in cs:
                print(f"{k:24s} {cs[k]}")
        print(f"{'logs':24s} {args.out}")
    codes = [c for c in summary["exit_codes"].values() if c is not None]
    return 0 if all(c == 0 for c in codes) else 1


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - python -m entry
    parser = argparse.ArgumentParser(prog="python -m teleonudge.plant.live_cli")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
