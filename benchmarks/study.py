"""Benchmark: simulated trial-seconds per wall second of the studies' trial runners, and the Ray
executor's speed-up.

- ``model_level_rtf``: model-level trials (insertion and gearbox, modes without a recommender
  and ``full`` with the bandit; a bounded-rational and a model-matched participant) in one
  process (= one core; BLAS limited to one thread by the in-process executor itself —
  ``LocalExecutor(workers=0)``, what ``teleonudge study --workers 0`` runs — as in the engines'
  pool and Ray workers, see ``model_level_blas_threads``): simulated trial time / wall time, with logs. The batched engine when
  it is available (``--engine batched``), else the exact engine (one FollowerOperator per
  trial). Peer, in the same run: the follower room's plain closed loop
  (``teleonudge.follower.simulate.simulate_follower``, no task coordination, no recommender,
  no logs) on the same insertion.
- ``plant_level_rtf``: plant-level insertion trials (lockstep MuJoCo runtime with the
  participant on the plant's follower driver), simulated / wall.
- ``ray_speedup_2``: the same small study through the Ray executor with 2 workers vs 1 worker
  (Ray started before timing).

``model_level_sensor_log_ceiling_rtf``: the rate that writing the model-level trials' sensor
logs (arm and haptic rows at 1/dt through the plant's block writer) alone would allow — an
upper bound on ``model_level_rtf`` set by the log format, not by the engine.

Wall-clock figures depend on what else the machine runs: the JSON carries the 1/5/15-minute
load averages at the start and the end, and the model- and plant-level rates per CPU second
of this process (``*_rtf_cpu``) next to the wall-clock ones.

    python benchmarks/study.py [--quick] [--engine exact|batched]

The last line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("teleonudge", "numpy", "casadi", "mujoco", "ray"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def model_level(engine: str, quick: bool, scratch: Path) -> dict:
    from teleonudge.studies.executors import LocalExecutor
    from teleonudge.studies.participants import draw_participants, model_matched
    from teleonudge.studies.protocol import TrialSpec
    from teleonudge.studies.trial import StudyContext, TrialJob, prepare_trial

    # many participants per (task, mode) so the batched engine steps them together; half of
    # them model-matched, half drawn at mismatch 1 (reaction delays make the Smith predictor run)
    n = 8 if quick else 64
    if engine == "exact":
        n = 2 if quick else 4
    people = [model_matched(f"M{i:03d}") for i in range(n // 2)] + list(
        draw_participants(n - n // 2, np.random.default_rng(11), mismatch=1.0, prefix="B"))
    groups = [("insertion", "base", "none", "peg_medium", 180.0), ("gearbox", "base", "none", "", 300.0),
              ("insertion", "full", "bandit", "peg_medium", 180.0)]
    jobs = []
    for g, (task, mode, rec, peg, limit) in enumerate(groups):
        for i, p in enumerate(people):
            spec = TrialSpec(p.participant_id, 1, task, mode, limit, 1000 * (g + 1) + i, peg=peg, repetition=1)
            jobs.append(TrialJob(spec, p, rec, "", arm=rec))
    ctx = StudyContext()
    for j in {(j.spec.task, j.spec.mode): j for j in jobs}.values():  # gains derived before timing
        prepare_trial(j, ctx)
    root = scratch / "model"
    ex = LocalExecutor(workers=0, progress=False)
    warm = [dataclasses.replace(j, arm=f"warm-{j.arm}") for j in jobs[:: max(1, len(people))]]
    ex.run(scratch / "warm", warm, ctx, engine=engine, batch_size=len(jobs))  # compiled code loaded, caches filled
    t0, c0 = time.perf_counter(), time.process_time()
    res = ex.run(root, jobs, ctx, engine=engine, batch_size=len(jobs))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    sim = sum(r["simulated_time"] for r in res.values())
    return {"trials": len(jobs), "simulated_s": sim, "wall_s": wall, "cpu_s": cpu, "rtf": sim / wall, "rtf_cpu": sim / cpu,
            "sensor_log_ceiling": _sensor_log_ceiling(root, next(iter(res.values())), scratch)}


def _sensor_log_ceiling(root: Path, result: dict, scratch: Path) -> float:
    """Simulated trial-seconds per wall second that writing the sensor logs alone allows: one
    trial's own arm and haptic rows written again through the plant's block writer
    (SensorLogWriter.write_rows, the path the batched engine uses), in blocks of 200 rows. The
    model-level figure cannot exceed it, whatever the engine."""
    from teleonudge.plant.logs import TrialLogs

    def rows(path: Path) -> tuple[np.ndarray, np.ndarray]:
        lines = path.read_text().splitlines()[1:]
        a = np.array([[float(v) for v in ln.split(";")] for ln in lines])
        return a[:, 0], a[:, 1:]

    logs = root / result["log_dir"]
    (ta, arm), (th, hap) = rows(logs / "arm.csv"), rows(logs / "haptic.csv")
    out = TrialLogs(scratch / "ceiling")
    reps = 5
    t0 = time.perf_counter()
    for r in range(reps):
        shift = r * (float(ta[-1]) + 1.0)
        for i in range(0, len(ta), 200):
            out.arm.write_rows(ta[i:i + 200] + shift, arm[i:i + 200])
            out.haptic.write_rows(th[i:i + 200] + shift, hap[i:i + 200])
    wall = time.perf_counter() - t0
    out.close()
    return reps * float(result["simulated_time"]) / wall


def follower_peer(quick: bool) -> dict:
    from teleonudge.follower.lqg import TaskPhases
    from teleonudge.follower.operator import OperatorParams
    from teleonudge.follower.simulate import simulate_follower
    from teleonudge.studies import cache
    from teleonudge.studies.trial import _gain_grid
    from teleonudge.studies.world import ModelLevelConfig, task_world

    cfg = ModelLevelConfig.load()
    w = task_world("insertion", cfg, "peg_medium")
    gains = cache.gains_for(w.params, "insertion", _gain_grid(cfg))
    phases = TaskPhases.from_config("insertion")
    target = w.to_model(w.mouth_w())
    sim = wall = 0.0
    for s in range(2 if quick else 4):
        t0 = time.perf_counter()
        tr = simulate_follower(w.params, phases, gains, OperatorParams(), target, np.random.default_rng(s), 30.0)
        wall += time.perf_counter() - t0
        sim += len(tr.t) * w.params.dt
    return {"simulated_s": sim, "wall_s": wall, "rtf": sim / wall}


def plant_level(quick: bool, scratch: Path) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from teleonudge.studies.participants import model_matched
    from teleonudge.studies.plant_level import run_plant_trial
    from teleonudge.studies.protocol import TrialSpec
    from teleonudge.studies.trial import StudyContext, TrialJob

    sim = wall = cpu = 0.0
    n = 1 if quick else 2
    for s in range(n):
        spec = TrialSpec("P", 1, "insertion", "base", 180.0, 300 + s, peg="peg_medium")
        out = scratch / f"plant{s}"
        c0 = time.process_time()
        r = run_plant_trial(TrialJob(spec, model_matched("P"), "none", str(out)), StudyContext(), 10.0 if quick else 20.0)
        cpu += time.process_time() - c0
        sim += r["simulated_time"]
        wall += r["wall_time"]
    return {"trials": n, "simulated_s": sim, "wall_s": wall, "rtf": sim / wall, "rtf_cpu": sim / cpu}


def ray_speedup(quick: bool, scratch: Path) -> dict:
    import ray

    from teleonudge.studies.executors import RayExecutor
    from teleonudge.studies.participants import draw_participants
    from teleonudge.studies.protocol import TrialSpec
    from teleonudge.studies.trial import StudyContext, TrialJob, prepare_trial

    people = draw_participants(4 if quick else 6, np.random.default_rng(3), mismatch=0.5)
    jobs = [TrialJob(TrialSpec(p.participant_id, 1, "insertion", "base", 180.0, 500 + i, peg="peg_medium"), p, "none", "",
                     arm="none") for i, p in enumerate(people)]
    ctx = StudyContext()
    prepare_trial(jobs[0], ctx)
    times = {}
    for workers in (1, 2):
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
        ex = RayExecutor(progress=False)
        warm = scratch / f"ray_warm{workers}"
        ex.run(warm, jobs[:workers], ctx)  # workers started and their caches filled
        t0 = time.perf_counter()
        ex.run(scratch / f"ray{workers}", jobs, ctx)
        times[workers] = time.perf_counter() - t0
        ray.shutdown()
    return {"trials": len(jobs), "wall_1": times[1], "wall_2": times[2], "speedup": times[1] / times[2]}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--engine", choices=("exact", "batched"), default=None,
                        help="model-level engine (default: batched if available, else exact)")
    args = parser.parse_args(argv)
    engine = args.engine
    if engine is None:
        try:
            import teleonudge.studies.batch  # noqa: F401

            engine = "batched"
        except ImportError:
            engine = "exact"
    scratch = Path(tempfile.mkdtemp(prefix="teleonudge-bench-study-"))
    load_start = [round(v, 2) for v in os.getloadavg()]
    try:
        from teleonudge.studies.executors import one_numeric_thread

        # the executor limits BLAS to one thread for its run (and restores it): no limit around it
        # here, so the figure is what the CLI's in-process run gets
        ml = model_level(engine, args.quick, scratch)
        with one_numeric_thread() as limited:  # the peer on one core too (it runs outside an executor)
            peer = follower_peer(args.quick)
        blas = (f"one thread ({limited}; set by LocalExecutor(workers=0) itself, as in the CLI and in pool/Ray workers)"
                if limited is not None else "unlimited (neither threadpoolctl nor an OpenBLAS found)")
        print(f"model level ({engine}): {ml['trials']} trials, {ml['simulated_s']:.1f} s simulated in {ml['wall_s']:.1f} s "
              f"-> {ml['rtf']:.1f} trial-s per wall-s (one core; {ml['rtf_cpu']:.1f} per CPU-s); writing the sensor "
              f"logs alone allows {ml['sensor_log_ceiling']:.0f}", file=sys.stderr)
        print(f"peer simulate_follower: {peer['simulated_s']:.1f} s simulated in {peer['wall_s']:.1f} s -> {peer['rtf']:.1f}",
              file=sys.stderr)
        pl = plant_level(args.quick, scratch)
        print(f"plant level: {pl['simulated_s']:.1f} s simulated in {pl['wall_s']:.1f} s -> {pl['rtf']:.2f} "
              f"({pl['rtf_cpu']:.2f} per CPU-s)", file=sys.stderr)
        try:
            rs = ray_speedup(args.quick, scratch)
            print(f"ray: {rs['trials']} trials, 1 worker {rs['wall_1']:.1f} s, 2 workers {rs['wall_2']:.1f} s -> "
                  f"x{rs['speedup']:.2f}", file=sys.stderr)
            speed = rs["speedup"]
        except ImportError:
            print("ray not installed (pip install 'teleonudge[dist]'): ray_speedup_2 not measured", file=sys.stderr)
            speed = None
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    out = {"benchmark": "study",
           "figures": {"model_level_rtf": round(ml["rtf"], 2), "plant_level_rtf": round(pl["rtf"], 3),
                       "ray_speedup_2": None if speed is None else round(speed, 3),
                       "model_level_engine": engine, "peer_follower_rtf": round(peer["rtf"], 2),
                       "model_level_rtf_cpu": round(ml["rtf_cpu"], 2),
                       "model_level_sensor_log_ceiling_rtf": round(ml["sensor_log_ceiling"], 1),
                       "model_level_blas_threads": blas, "plant_level_rtf_cpu": round(pl["rtf_cpu"], 3),
                       "load_average_start": load_start, "load_average_end": [round(v, 2) for v in os.getloadavg()]},
           "peer": "teleonudge.follower.simulate.simulate_follower (plain closed loop, same insertion, same process)",
           "versions": _versions()}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
