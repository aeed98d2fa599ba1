"""Plant benchmark: simulated seconds per wall second of the complete lockstep loop against the
bare ``mj_step`` of the same scene, in the same run, on one core.

Complete loop: insertion scene, impedance + haptic + virtual device (compiled, fused with
MuJoCo's step), follower operator (100 Hz), nudge manager hosting the bandit (2 Hz decisions,
10 Hz distribution), state machines (100 Hz), head control and 200 Hz logs. The trial runs
until the peg is inserted (contact phase included). Peer: bare ``mujoco.mj_step`` of the same
model from the final state of the trial (peg in the hole, in contact), ctrl held.

Figures: ``realtime_factor`` (complete loop), ``physics_realtime_factor`` (bare mj_step in
contact), ``overhead_ratio`` (loop wall time / bare physics wall time per simulated second),
plus ``loop_only_realtime_factor`` (the compiled 1 kHz loop with physics, no Python-side
tasks), ``physics_free_realtime_factor`` (bare mj_step at the start pose, free space) and the
follower's cost per call.

Usage: ``python benchmarks/plant.py [--quick]``; the last line is the JSON record.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from importlib import metadata

import mujoco
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def bare_steps(rt, n: int) -> float:
    """Wall seconds per simulated second of plain mj_step from the runtime's current state."""
    m, d = rt.plant.model, rt.plant.data
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        mujoco.mj_step(m, d, n)
        best = min(best, (time.perf_counter() - t0) / (n * m.opt.timestep))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (smoke test)")
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    except (AttributeError, OSError):  # pragma: no cover
        pass
    from teleonudge.plant.runtime import LockstepRuntime, TrialSpec
    from teleonudge.studies.recommenders import make_recommender

    duration = 4.0 if args.quick else 30.0
    with tempfile.TemporaryDirectory() as tmp:
        # warm-up: compile the loop, load caches
        LockstepRuntime(TrialSpec(operator="scripted", duration=0.5, seed=0, out=f"{tmp}/warm")).run()
        rec = make_recommender("bandit", np.random.default_rng([0, 1]))
        rt = LockstepRuntime(TrialSpec(recommender=rec, recommender_name="bandit", operator="follower", duration=duration,
                                       seed=0, out=f"{tmp}/trial"))
        summary = rt.run()
        loop_wall_per_s = summary["wall_time"] / summary["simulated_time"]
        n = 500 if args.quick else 3000
        phys_contact = bare_steps(rt, n)
        ncon = rt.plant.data.ncon
        # loop only (compiled loop + physics, no Python-side tasks) from the same state
        core = rt.core
        t0 = time.perf_counter()
        core.advance(n)
        loop_only = (time.perf_counter() - t0) / (n * rt.dt)
        # physics at the start pose (free space, pegs asleep)
        rt2 = LockstepRuntime(TrialSpec(operator="scripted", duration=1.0, seed=0))
        rt2.core.advance(300)
        phys_free = bare_steps(rt2, n)
        # follower cost per call
        op = rt.operator
        obs = rt.operator_observation()
        t0 = time.perf_counter()
        calls = 50 if args.quick else 200
        for _ in range(calls):
            op.act(obs)
        follower_us = (time.perf_counter() - t0) / calls * 1e6
    figures = {
        "realtime_factor": 1.0 / loop_wall_per_s,
        "physics_realtime_factor": 1.0 / phys_contact,
        "overhead_ratio": loop_wall_per_s / phys_contact,
        "loop_only_realtime_factor": 1.0 / loop_only,
        "physics_free_realtime_factor": 1.0 / phys_free,
        "follower_call_us": follower_us,
        "contacts_at_end": int(ncon),
        "trial_success": bool(summary["success"]),
        "simulated_s": summary["simulated_time"],
        "fused_loop": bool(summary["fused_loop"]),
    }
    for k, v in figures.items():
        print(f"{k:30s} {v:.3f}" if isinstance(v, float) else f"{k:30s} {v}")
    versions = {p: metadata.version(p) for p in ("mujoco", "numpy", "numba", "teleonudge")}
    print(json.dumps({"benchmark": "plant", "figures": figures, "peer": "bare mujoco.mj_step of the same scene (in contact)",
                      "versions": versions}))


if __name__ == "__main__":
    main()
