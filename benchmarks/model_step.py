"""Benchmark: one step and one Jacobian of the 3-DoF delayed teleoperation model.

CasADi (SX virtual machine) vs Drake (the diagram's own discrete update) vs the numpy path, on
the same linear model (Drake realises the linear model only), plus the numpy path on a batch
of 128 parameter vectors, and the nonlinear (contact + saturating guidance, RK4) model for
CasADi and numpy. Prints one JSON line last (ARCHITECTURE.md).

    python benchmarks/model_step.py [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import time
from importlib import metadata

import numpy as np


def per_call_us(fn, number: int, repeat: int) -> float:
    """Median over ``repeat`` runs of the mean time per call [us]."""
    fn()  # warm up
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        runs.append((time.perf_counter() - t0) / number * 1e6)
    return statistics.median(runs)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    args = parser.parse_args(argv)
    number, repeat = (200, 3) if args.quick else (2000, 7)

    from teleonudge.models.drake_teleop import DrakeTeleopModel
    from teleonudge.models.params import ContactHole, EnvironmentParams, TeleopParams
    from teleonudge.models.teleop import TeleopModel
    from teleonudge.models.vocabulary import AssistParams

    base = TeleopParams.from_config()  # 3-DoF, dt 10 ms, 2-step delay each way
    linear = dataclasses.replace(
        base,
        guidance=dataclasses.replace(base.guidance, saturation_distance=float("inf"), angular_saturation=float("inf")),
    )
    nonlinear = dataclasses.replace(
        base, environment=EnvironmentParams(holes=(ContactHole(center=(0.45, 0.0), top=0.25),))
    )
    rng = np.random.default_rng(0)
    model = TeleopModel(linear)
    theta = model.theta(AssistParams(guidance_scale=1.0, workspace_scale=1.5, haptic_resistance_scale=0.5), [0.5, 0.0, 0.2])
    x = model.rest_state(theta) + rng.normal(scale=1e-3, size=model.nx)
    u = rng.normal(size=3)
    drake = DrakeTeleopModel(linear, theta)
    assert np.allclose(drake.step(x, u), model.step(x, u, theta), atol=1e-10)

    xb = np.broadcast_to(x, (1, model.nx)).copy()
    ub = u[None].copy()
    tb = theta[None].copy()
    thetas = np.tile(theta, (128, 1))
    thetas[:, :3] = rng.uniform([0.0, 0.5, 0.0], [2.0, 3.0, 2.0], size=(128, 3))
    xs = np.tile(x, (128, 1))
    us = rng.normal(size=(128, 3))

    figures = {
        "casadi_step_us": per_call_us(lambda: model.step(x, u, theta), number, repeat),
        "drake_step_us": per_call_us(lambda: drake.step(x, u), number // 4 or 1, repeat),
        "numpy_step_us": per_call_us(lambda: model.step_batch(xb, ub, tb), number // 4 or 1, repeat),
        "casadi_jacobian_us": per_call_us(lambda: model.jacobians(x, u, theta), number, repeat),
        "numpy_batch128_step_us": per_call_us(lambda: model.step_batch(xs, us, thetas), number // 10 or 1, repeat),
    }
    nl = TeleopModel(nonlinear)
    xn = nl.rest_state(theta) + rng.normal(scale=1e-3, size=nl.nx)
    figures["casadi_step_nonlinear_us"] = per_call_us(lambda: nl.step(xn, u, theta), number, repeat)
    figures["casadi_jacobian_nonlinear_us"] = per_call_us(lambda: nl.jacobians(xn, u, theta), number, repeat)
    figures["numpy_batch128_step_nonlinear_us"] = per_call_us(
        lambda: nl.step_batch(np.tile(xn, (128, 1)), us, thetas), number // 10 or 1, repeat
    )
    figures["drake_over_casadi_step"] = figures["drake_step_us"] / figures["casadi_step_us"]
    figures["numpy_batch128_per_vector_us"] = figures["numpy_batch128_step_us"] / 128
    figures["casadi_over_numpy_batch_per_vector"] = figures["casadi_step_us"] / figures["numpy_batch128_per_vector_us"]
    result = {
        "benchmark": "model_step",
        "figures": {k: round(v, 3) for k, v in figures.items()},
        "peer": "drake (DiscreteTimeApproximation + DiscreteTimeDelay diagram, EvalUniquePeriodicDiscreteUpdate)",
        "versions": {
            "python": platform.python_version(),
            **{pkg: metadata.version(pkg) for pkg in ("casadi", "drake", "numpy", "teleonudge")},
        },
        "model": {"dof": 3, "dt_s": base.dt, "delay_steps": base.delay_steps, "nx": model.nx},
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
