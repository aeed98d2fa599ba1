"""Plant benchmark: simulated seconds per second of the complete lockstep loop against the bare
``mj_step`` of the same scene *on the same trajectory*, in the same run, on one core.

Complete loop: insertion scene, impedance + haptic + virtual device (compiled, fused with
MuJoCo's step), follower operator, nudge manager hosting the bandit (2 Hz decisions, 10 Hz
distribution), state machines (100 Hz), head control (200 Hz) and 200 Hz logs. The trial runs
until the peg is inserted and the arm is home again.

Peer (honest physics in contact): a second, identical trial (same seed: the runtime is
bit-for-bit deterministic) records the control vector of every tick and a copy of the MuJoCo
state when the peg first touches the receptacle; the bare physics is then ``mj_step`` replayed
with those controls from that state — the very contact trajectory the loop simulated (the
replay's final state is checked to equal the trial's, bit for bit). The replay is a compiled
loop (numba calling libmujoco's ``mj_step``), so no Python overhead is charged to the peer.

Times are CPU seconds of the benchmark thread (``time.thread_time``: on an idle core the same as
wall time; on this shared machine wall time also counts other processes), best of ``--repeat``
runs; wall-clock factors are reported alongside, with the load average.

Figures: ``realtime_factor`` (complete loop while the peg is in contact), ``physics_realtime_factor``
(bare mj_step of the same contact trajectory), ``overhead_ratio`` (loop time / physics time on that
trajectory); the same over the whole trial (``*_trial``); the per-component cost of the loop
from an instrumented third trial; and the follower's cost per call.

Usage: ``python benchmarks/plant.py [--quick] [--repeat N]``; the last line is the JSON record.
"""

from __future__ import annotations

import argparse
import collections
import copy
import ctypes
import json
import os
import tempfile
import time
from importlib import metadata
from typing import Any

import mujoco
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def _make_replayer() -> Any:
    """A compiled loop ``replay(model_ptr, data_ptr, ctrl_view, ctrls)``: ctrl <- ctrls[k]; mj_step."""
    import numba

    from teleonudge.plant import teleop

    lib = teleop._LIB
    step = lib.mj_step
    step.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    step.restype = None

    @numba.njit(nogil=True)
    def replay(mp, dp, ctrl, ctrls):  # pragma: no cover - compiled
        for k in range(ctrls.shape[0]):
            for i in range(ctrls.shape[1]):
                ctrl[i] = ctrls[k, i]
            step(mp, dp)

    return replay


def _peg_touches_receptacle(rt: Any) -> bool:
    m, d = rt.plant.model, rt.plant.data
    peg = rt.scene.part_body[rt.peg]
    rec = m.body("receptacle").id
    gb = m.geom_bodyid
    for i in range(d.ncon):
        c = d.contact[i]
        b1, b2 = gb[c.geom1], gb[c.geom2]
        if (b1 == peg and b2 == rec) or (b2 == peg and b1 == rec):
            return True
    return False


def _spec(rec_name: str, duration: float, out: str) -> Any:
    from teleonudge.plant.runtime import TrialSpec
    from teleonudge.studies.recommenders import make_recommender

    rec = make_recommender(rec_name, np.random.default_rng([0, 1]))
    return TrialSpec(recommender=rec, recommender_name=rec_name, operator="follower", duration=duration, seed=0, out=out)


def timed_trial(duration: float, out: str, chunk: int = 100) -> dict[str, Any]:
    """The complete loop, timed: CPU and wall seconds before / while the peg touches the
    receptacle (the contact phase starts at the first 100-tick boundary with contact)."""
    from teleonudge.plant.runtime import LockstepRuntime

    rt = LockstepRuntime(_spec("bandit", duration, out))
    n_total = int(round(duration / rt.dt))
    rt.begin()
    k0 = None
    cpu = {"free": 0.0, "contact": 0.0}
    wall = {"free": 0.0, "contact": 0.0}
    reason = None
    while rt.tick < n_total and reason is None:
        phase = "free" if k0 is None else "contact"
        c0, w0 = time.thread_time(), time.perf_counter()
        reason = rt.advance(min(rt.tick + chunk, n_total))
        cpu[phase] += time.thread_time() - c0
        wall[phase] += time.perf_counter() - w0
        if k0 is None and _peg_touches_receptacle(rt):
            k0 = rt.tick
    summary = rt._finish(reason or "duration")
    return {"k0": k0, "ticks": rt.tick, "cpu": cpu, "wall": wall, "summary": summary, "ncon": int(rt.plant.data.ncon)}


def recorded_trial(duration: float, out: str, k0: int) -> dict[str, Any]:
    """The same trial stepped tick by tick: the control vector of every tick, MuJoCo state
    copies at tick 0 and at the contact start ``k0``, and the final state."""
    from teleonudge.plant.runtime import LockstepRuntime

    rt = LockstepRuntime(_spec("bandit", duration, out))
    d = rt.plant.data
    core = rt.core
    advance = core.advance
    ctrls: list[np.ndarray] = []
    snaps: dict[int, Any] = {0: copy.copy(d)}

    def stepwise(n: int) -> None:
        for _ in range(n):
            if len(ctrls) == k0:
                snaps[k0] = copy.copy(d)
            advance(1)
            ctrls.append(d.ctrl.copy())

    core.advance = stepwise
    summary = rt.run()
    return {"rt": rt, "ctrls": np.array(ctrls), "snaps": snaps, "final": copy.copy(d), "summary": summary}


def replay_cost(model: Any, snap: Any, ctrls: np.ndarray, final: Any | None, replay: Any, repeat: int) -> tuple[float, float, bool]:
    """Best CPU and wall seconds of the compiled mj_step replay; whether the end state equals ``final``."""
    best_cpu, best_wall, same = np.inf, np.inf, False
    for _ in range(repeat):
        d = copy.copy(snap)
        c0, w0 = time.thread_time(), time.perf_counter()
        replay(model._address, d._address, d.ctrl, ctrls)
        best_cpu = min(best_cpu, time.thread_time() - c0)
        best_wall = min(best_wall, time.perf_counter() - w0)
        if final is not None:
            same = bool(np.array_equal(d.qpos, final.qpos) and np.array_equal(d.qvel, final.qvel))
    return best_cpu, best_wall, same


def component_costs(duration: float, out: str) -> dict[str, Any]:
    """CPU cost of each task of the loop (wrapped with timers) over one more identical trial."""
    from teleonudge.plant.runtime import LockstepRuntime

    rt = LockstepRuntime(_spec("bandit", duration, out))
    acc: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0])

    def wrap(obj: Any, name: str, label: str) -> None:
        f = getattr(obj, name)

        def w(*a: Any, **k: Any) -> Any:
            t0 = time.thread_time()
            r = f(*a, **k)
            e = acc[label]
            e[0] += 1
            e[1] += time.thread_time() - t0
            return r

        setattr(obj, name, w)

    for name in ("_state_step", "_coordinate", "_decide", "_drain_logs", "operator_observation"):
        wrap(rt, name, name.lstrip("_"))
    wrap(rt.core, "advance", "loop_and_physics")
    wrap(rt.operator, "act", "operator_act")
    wrap(rt.plant, "update_perception", "perception")
    c0 = time.thread_time()
    s = rt.run()
    total = time.thread_time() - c0
    sim = s["simulated_time"]
    out_d = {k: {"calls": int(n), "us_per_call": t / max(n, 1) * 1e6, "us_per_sim_ms": t / sim * 1e3} for k, (n, t) in acc.items()}
    top = sum(v[1] for k, v in acc.items() if k not in ("perception", "operator_observation"))
    out_d["rest"] = {"us_per_sim_ms": (total - top) / sim * 1e3}
    return out_d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a shorter trial (smoke test; still reaches contact)")
    ap.add_argument("--repeat", type=int, default=3, help="timed loop trials (best of) and replays")
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    except (AttributeError, OSError):  # pragma: no cover
        pass
    from teleonudge.plant.runtime import LockstepRuntime, TrialSpec

    duration = 5.0 if args.quick else 60.0
    repeat = 1 if args.quick else max(1, args.repeat)
    replay = _make_replayer()
    with tempfile.TemporaryDirectory() as tmp:
        # warm-up: compile the loop, load caches
        LockstepRuntime(TrialSpec(operator="scripted", duration=0.5, seed=0, out=f"{tmp}/warm")).run()
        runs = [timed_trial(duration, f"{tmp}/trial{i}") for i in range(repeat)]
        k0 = runs[0]["k0"]
        if k0 is None:
            raise SystemExit("the peg never touched the receptacle: no contact phase to time (use a longer trial)")
        ticks = runs[0]["ticks"]
        if any(r["k0"] != k0 or r["ticks"] != ticks for r in runs):
            raise SystemExit("repeated trials differ: the runtime is not deterministic")
        best = min(runs, key=lambda r: r["cpu"]["contact"])
        rec = recorded_trial(duration, f"{tmp}/recorded", k0)
        if len(rec["ctrls"]) != ticks:
            raise SystemExit(f"recorded trial ran {len(rec['ctrls'])} ticks, timed one {ticks}")
        model = rec["rt"].plant.model
        scratch = copy.copy(rec["snaps"][0])  # kept alive while the compiled loop uses its address
        replay(model._address, scratch._address, scratch.ctrl, rec["ctrls"][:2])  # compile
        pc_cpu, pc_wall, same = replay_cost(model, rec["snaps"][k0], rec["ctrls"][k0:], rec["final"], replay, repeat)
        pf_cpu, pf_wall, _ = replay_cost(model, rec["snaps"][0], rec["ctrls"][:k0], None, replay, repeat)
        if not same:
            raise SystemExit("the mj_step replay did not reproduce the trial's trajectory")
        comp = component_costs(duration, f"{tmp}/components")
        # the follower's cost per call at a state of the trial
        op = rec["rt"].operator
        obs = rec["rt"].operator_observation()
        calls = 50 if args.quick else 300
        c0 = time.thread_time()
        for _ in range(calls):
            op.act(obs)
        follower_us = (time.thread_time() - c0) / calls * 1e6
    dt = rec["rt"].dt
    t_contact = (ticks - k0) * dt
    t_trial = ticks * dt
    loop_contact = best["cpu"]["contact"]
    loop_trial = best["cpu"]["contact"] + best["cpu"]["free"]
    figures = {
        "realtime_factor": t_contact / loop_contact,
        "physics_realtime_factor": t_contact / pc_cpu,
        "overhead_ratio": loop_contact / pc_cpu,
        "realtime_factor_trial": t_trial / loop_trial,
        "physics_realtime_factor_trial": t_trial / (pc_cpu + pf_cpu),
        "overhead_ratio_trial": loop_trial / (pc_cpu + pf_cpu),
        "realtime_factor_wall": t_contact / best["wall"]["contact"],
        "physics_realtime_factor_wall": t_contact / pc_wall,
        "physics_free_realtime_factor": k0 * dt / pf_cpu,
        "loop_us_per_sim_ms_contact": loop_contact / t_contact * 1e3,
        "physics_us_per_step_contact": pc_cpu / (ticks - k0) * 1e6,
        "python_and_control_us_per_sim_ms_contact": (loop_contact - pc_cpu) / t_contact * 1e3,
        "follower_call_us": follower_us,
        "contact_phase_s": t_contact,
        "trial_s": t_trial,
        "replay_identical": same,
        "contacts_at_end": best["ncon"],
        "trial_success": bool(best["summary"]["success"]),
        "fused_loop": bool(best["summary"]["fused_loop"]),
        "load_average_1min": os.getloadavg()[0],
        "components_us_per_sim_ms": {k: round(v["us_per_sim_ms"], 2) for k, v in comp.items()},
        "components_us_per_call": {k: round(v["us_per_call"], 1) for k, v in comp.items() if "us_per_call" in v},
    }
    for k, v in figures.items():
        print(f"{k:42s} {v:.3f}" if isinstance(v, float) else f"{k:42s} {v}")
    versions = {p: metadata.version(p) for p in ("mujoco", "numpy", "numba", "teleonudge")}
    print(json.dumps({"benchmark": "plant", "figures": figures,
                      "peer": "bare mujoco.mj_step replaying the loop's own contact trajectory (same controls, same states)",
                      "versions": versions}))


if __name__ == "__main__":
    main()
