"""Benchmark: the follower's EKF belief and gain derivation.

- one EKF predict + update on the 3-DoF delayed model: ours (BeliefEKF) vs filterpy's
  ExtendedKalmanFilter driven by the same model callables, in the same run;
- batched belief propagation for 128 candidates x 100 steps (each candidate its own theta and
  information structure phi, linearised once at the decision point; the covariance recursion of
  the linearised belief does not depend on the measurements, the means follow the noiseless
  prediction): ekf_predict_batch / ekf_update_batch;
- deriving the gains of every phase of the insertion task.

    python benchmarks/follower.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import warnings
import platform
import statistics
import time
from importlib import metadata

import numpy as np


def timed_ms(fn, repeat: int) -> float:
    fn()
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(runs)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    # filterpy inverts S explicitly and warns on the 1e12 variances of switched-off cues
    warnings.simplefilter("ignore")
    steps, repeat = (100, 3) if args.quick else (1000, 5)

    from filterpy.kalman import ExtendedKalmanFilter

    from teleonudge.follower.ekf import BeliefEKF, ekf_predict_batch, ekf_update_batch
    from teleonudge.follower.lqg import TaskPhases, derive_gains
    from teleonudge.models.observation import ObservationModel
    from teleonudge.models.params import TeleopParams
    from teleonudge.models.teleop import TeleopModel
    from teleonudge.models.vocabulary import AssistParams, Cue

    params = TeleopParams.from_config()
    model = TeleopModel(params)
    obs = ObservationModel(model)
    theta = model.theta(AssistParams(guidance_scale=1.0, workspace_scale=1.5), [0.52, 0.03, 0.22])
    phi = obs.phi([Cue.distance])
    x0 = model.rest_state(theta)
    rng = np.random.default_rng(0)
    inputs = rng.normal(scale=2.0, size=(steps, 3))
    world = [x0]
    for u in inputs:
        world.append(model.step(world[-1], u, theta))
    ys = [obs.sample(rng, x, theta, phi) for x in world[1:]]
    cov0 = np.eye(model.nx) * 1e-4

    belief = BeliefEKF(model, obs, x0, cov0, theta, phi)
    belief.process_noise()  # Q once, as the peer gets it

    def ours():
        b = belief
        b.mean, b.cov = x0.copy(), cov0.copy()
        for u, y in zip(inputs, ys):
            b.predict(u)
            b.update(y)

    q = model.process_noise_cov(theta)

    class NonlinearEKF(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = model.step(self.x, u, theta)

    def peer():
        f = NonlinearEKF(dim_x=model.nx, dim_z=obs.ny, dim_u=3)
        f.x, f.P, f.Q = x0.copy(), cov0.copy(), q
        for u, y in zip(inputs, ys):
            f.F = model.state_jacobian(f.x, u, theta)
            f.predict(u)
            f.update(y, lambda x: obs.jacobian(x, theta), lambda x: obs.observe(x, theta), R=obs.noise_cov(f.x, theta, phi))

    ekf_us = timed_ms(ours, repeat) * 1e3 / steps
    filterpy_us = timed_ms(peer, repeat) * 1e3 / steps

    # batched belief propagation: 128 candidates x 100 steps
    n_cand, horizon = 128, 100
    cand_theta = np.tile(theta, (n_cand, 1))
    cand_theta[:, :3] = rng.uniform([0.0, 0.5, 0.0], [2.0, 3.0, 2.0], size=(n_cand, 3))
    cand_phi = rng.integers(0, 2, size=(n_cand, obs.nphi)).astype(float)
    u0 = np.zeros(3)

    def batched():
        a = np.stack([model.state_jacobian(x0, u0, t) for t in cand_theta])
        c = np.stack([obs.jacobian(x0, t) for t in cand_theta])
        qs = np.stack([model.process_noise_cov(t) for t in cand_theta[:1]])[0]
        means = np.tile(x0, (n_cand, 1))
        covs = np.tile(cov0, (n_cand, 1, 1))
        us = np.zeros((n_cand, 3))
        for _ in range(horizon):
            means, covs = ekf_predict_batch(means, covs, model.step_batch(means, us, cand_theta), a, qs)
            r = obs.noise_var_batch(means, cand_theta, cand_phi)
            means, covs, _ = ekf_update_batch(means, covs, np.zeros((n_cand, obs.ny)), c, r)
        return covs

    def batched_linearised():
        """The same, with the means propagated by the affine model linearised at the decision
        point (f(x) ~ f(x0) + A (x - x0)), as a receding-horizon leader does: batched matmuls."""
        a = np.stack([model.state_jacobian(x0, u0, t) for t in cand_theta])
        f0 = model.step_batch(np.tile(x0, (n_cand, 1)), np.zeros((n_cand, 3)), cand_theta)
        offset = f0 - np.einsum("nij,j->ni", a, x0)
        c = obs.jacobian(x0, cand_theta[0])
        q0 = model.process_noise_cov(cand_theta[0])
        r = obs.noise_var_batch(np.tile(x0, (n_cand, 1)), cand_theta, cand_phi)
        means = np.tile(x0, (n_cand, 1))
        covs = np.tile(cov0, (n_cand, 1, 1))
        zero_innov = np.zeros((n_cand, obs.ny))
        for _ in range(horizon):
            means, covs = ekf_predict_batch(means, covs, np.einsum("nij,nj->ni", a, means) + offset, a, q0)
            means, covs, _ = ekf_update_batch(means, covs, zero_innov, c, r)
        return covs

    batched_ms = timed_ms(batched, max(1, repeat // 2))
    batched_lin_ms = timed_ms(batched_linearised, repeat)
    phases = TaskPhases.from_config("insertion")
    derive_ms = timed_ms(lambda: derive_gains(params, phases), repeat)
    figures = {
        "ekf_step_us": ekf_us,
        "filterpy_ekf_step_us": filterpy_us,
        "ekf_speedup_vs_filterpy": filterpy_us / ekf_us,
        "batched_belief_128x100_ms": batched_ms,
        "batched_belief_linearised_128x100_ms": batched_lin_ms,
        "gains_derive_ms": derive_ms,
    }
    result = {
        "benchmark": "follower",
        "figures": {k: round(v, 3) for k, v in figures.items()},
        "peer": "filterpy.kalman.ExtendedKalmanFilter (same model callables)",
        "versions": {"python": platform.python_version(),
                     **{p: metadata.version(p) for p in ("filterpy", "numpy", "scipy", "casadi", "teleonudge")}},
        "model": {"dof": 3, "nx": model.nx, "ny": obs.ny, "phases": len(phases.phases)},
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
