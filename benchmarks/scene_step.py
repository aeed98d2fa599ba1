"""Scene stepping cost and the engine-agnostic dynamics call (issue 3).

Figures (microseconds, median of repeated batches):

- ``arm_step_us`` — one ``mj_step`` of the bare platform (arm, head, table, wall);
- ``gearbox_step_us`` — one ``mj_step`` of the gearbox scene (parts resting, arm holding home);
- ``insertion_contact_step_us`` — one ``mj_step`` of the insertion scene with the grasped peg
  pressed onto the hole's rim (in contact);
- ``dyn_mujoco_us``, ``dyn_pinocchio_us``, ``dyn_drake_us`` — one ``ArmModel.terms(q, qd)``
  call (TCP pose, 6x7 Jacobian, M, g, Coriolis) per engine at random configurations; Drake's
  ``MultibodyPlant`` and Pinocchio are the peers of our MuJoCo path.

Usage: ``python benchmarks/scene_step.py [--quick]``. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import statistics
import time

import mujoco
import numpy as np

from teleonudge.models import robot as R
from teleonudge.plant import scenes as S

STIFFNESS = np.array([800.0, 800.0, 800.0, 800.0, 200.0, 200.0, 100.0])  # [N m/rad]


def _hold_torque(scene: S.Scene, q_ref: np.ndarray) -> np.ndarray:
    return S.joint_pd_torque(scene.arm_q(), scene.arm_qd(), q_ref, scene.arm_bias(), STIFFNESS, 1.0, scene.arm_mass_diag(), np.array(scene.robot.torque_limits))


def _time_steps(scene: S.Scene, q_ref: np.ndarray, batches: int, batch: int = 10) -> float:
    """Median cost [us] of one mj_step; the hold torque is refreshed between timed batches."""
    m, d = scene.model, scene.data
    samples = []
    for _ in range(batches):
        scene.set_arm_torque(_hold_torque(scene, q_ref))
        t0 = time.perf_counter()
        mujoco.mj_step(m, d, batch)
        samples.append((time.perf_counter() - t0) / batch * 1e6)
    return statistics.median(samples)


def _settle(scene: S.Scene, q_ref, seconds: float) -> None:
    for _ in range(int(seconds / scene.model.opt.timestep)):
        target = q_ref(scene.time) if callable(q_ref) else q_ref
        scene.set_arm_torque(_hold_torque(scene, target))
        mujoco.mj_step(scene.model, scene.data)


def bench_arm(batches: int) -> float:
    scene = S.build_arm_scene()
    q = scene.arm_q()
    _settle(scene, q, 0.2)
    return _time_steps(scene, q, batches)


def bench_gearbox(batches: int) -> float:
    scene = S.build_gearbox_scene(rng=np.random.default_rng(0))
    q = scene.arm_q()
    _settle(scene, q, 0.3)  # parts come to rest on the table
    return _time_steps(scene, q, batches)


def bench_insertion_contact(batches: int) -> tuple[float, float]:
    """Push the grasped peg 1.5 clearances off-axis onto the rim; time steps in contact."""
    scene = S.build_insertion_scene()
    task = scene.task
    peg = task.active_peg
    arm = R.make_arm("pinocchio", scene.robot)
    q0 = scene.arm_q()
    target = task.start_tcp_pose(peg)[:3, 3] + [1.5 * task.peg_clearance(peg) + 0.0005, 0.0, -task.start_height - 0.003]
    ik = R.solve_top_down_ik(arm, target, q0, yaw=task.receptacle.yaw, q_posture=q0)
    scene.set_gripper(0.0)

    def path(t: float) -> np.ndarray:
        s = min(t / 1.0, 1.0)
        return q0 + (ik.q - q0) * s * s * (3 - 2 * s)

    _settle(scene, path, 1.3)
    force = scene.contact_force(peg, exclude_fingers=True)
    return _time_steps(scene, ik.q, batches), force


def bench_dynamics(calls: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    lim = R.PandaLimits.from_urdf()
    qs = rng.uniform(lim.lower, lim.upper, (calls, 7))
    qds = rng.uniform(-1.0, 1.0, (calls, 7))
    out = {}
    for engine in ("mujoco", "pinocchio", "drake"):
        arm = R.make_arm(engine)
        for q, qd in zip(qs[:50], qds[:50]):  # warm up
            arm.terms(q, qd)
        reps = []
        for _ in range(5):
            t0 = time.perf_counter()
            for q, qd in zip(qs, qds):
                arm.terms(q, qd)
            reps.append((time.perf_counter() - t0) / calls * 1e6)
        out[f"dyn_{engine}_us"] = min(reps)  # best of 5: the least disturbed by other load
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smaller run for smoke tests")
    args = parser.parse_args()
    batches = 30 if args.quick else 300
    calls = 300 if args.quick else 5000

    figures: dict[str, float] = {}
    figures["arm_step_us"] = bench_arm(batches)
    print(f"arm_step_us               {figures['arm_step_us']:8.1f}")
    figures["gearbox_step_us"] = bench_gearbox(batches)
    print(f"gearbox_step_us           {figures['gearbox_step_us']:8.1f}")
    figures["insertion_contact_step_us"], force = bench_insertion_contact(batches)
    print(f"insertion_contact_step_us {figures['insertion_contact_step_us']:8.1f}   (peg/receptacle contact force {force:.1f} N)")
    figures.update(bench_dynamics(calls))
    for k in ("dyn_mujoco_us", "dyn_pinocchio_us", "dyn_drake_us"):
        print(f"{k:25s} {figures[k]:8.1f}")
    fastest = min(("mujoco", "pinocchio"), key=lambda e: figures[f"dyn_{e}_us"])
    print(f"faster engine for the 1 kHz controller: {fastest}")

    import pinocchio

    versions = {
        "mujoco": mujoco.__version__,
        "pinocchio": pinocchio.__version__,
        "drake": importlib.metadata.version("drake"),
        "numpy": np.__version__,
    }
    record = {
        "benchmark": "scene_step",
        "figures": {k: round(v, 2) for k, v in figures.items()},
        "peer": "pinocchio and drake MultibodyPlant for the dynamics call (dyn_*); MuJoCo mj_step for the scenes",
        "versions": versions,
        "quick": bool(args.quick),
        "insertion_contact_force_n": round(force, 2),
    }
    print(json.dumps(record))


if __name__ == "__main__":
    main()
