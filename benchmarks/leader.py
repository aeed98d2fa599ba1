"""Benchmark: one receding-horizon Stackelberg decision (N = 128 candidates, H = 100 steps =
1 s at 100 Hz, the 3-DoF delayed model of configs/teleop.toml) — teleonudge.leader against a
straightforward per-candidate loop built on filterpy's ExtendedKalmanFilter and
python-control's dlqr, computing the same decision in the same run; and one bilevel solve
(eq. 4.2, IPOPT, H = 100).

The candidates: 32 AssistParams around (0.5, 1.5, 0.5, 0) (guidance -0.5..+1, workspace
-0.5..+1, resistance 0/+0.5) times the 4 subsets of {distance, alignment_linear}. The naive
loop derives each candidate's follower gain with control.dlqr at the phase equilibrium and
steps filterpy's EKF (frozen Jacobians, R at the prior mean, as the leader's prediction model)
and the LQG command one candidate and one step at a time; the leader's GainSet holds the same
32 gains, so both compute one decision (their costs are compared).

Pinned to one core, BLAS single-threaded. Times: median over repeats of the wall time and of
the thread's CPU time (time.thread_time: what the decision itself costs, robust on a shared
machine where the wall time also counts the time other processes hold the core), and the
minimum wall time (the least disturbed run); the load average before and after is reported
with them. ``snapshot_decision_cpu_ms`` is the plant's path: ``decide(TaskSnapshot)`` with the
snapshot mapping and the belief tracker propagating 0.5 s (one decision period at 2 Hz).

    python benchmarks/leader.py [--quick]

The last line printed is one JSON object with the figures decision_ms, naive_decision_ms,
speedup, bilevel_solve_ms.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from importlib import metadata  # noqa: E402

import numpy as np  # noqa: E402


def _pin_one_core() -> str:
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
        return f"cpu {cpus[-1]}"
    except (AttributeError, OSError):  # pragma: no cover
        return "not pinned"


def naive_decision(lead, point, cands, new_cues):
    """The same decision, one candidate and one step at a time: python-control dlqr for the
    follower gain, filterpy's EKF for its belief."""
    import control
    from filterpy.kalman import ExtendedKalmanFilter

    from teleonudge.follower.lqg import phase_reference, phase_weights
    from teleonudge.leader.reference import _from_blocks, _remainder, _remainder_jacobian, linear_twin

    pm = lead.prediction
    model, obs = pm.model, pm.observation
    twin = linear_twin(model)
    lay = model.layout
    n, nx = model.n, model.nx
    spec = pm.phases[point.phase]
    prep = pm.prepare(point, cands)  # only for the task frames and the block-diagonal prior
    hor = pm.horizon
    sw = prep.step_weights
    w = pm.weights
    rpos = lay["robot_position"]
    costs = np.empty(cands.size)
    for i in range(cands.size):
        th = model.theta_from = model.theta(_assist(cands.assist[i, 0]), point.target)
        x_ref, u_ref = phase_reference(model, th, spec, point.target)
        a_ref, b_ref, _ = model.jacobians(x_ref, u_ref, th)
        q_lqr, r_lqr = phase_weights(model, spec)
        k_lqr, _, _ = control.dlqr(a_ref, b_ref, q_lqr, r_lqr)
        k_lqr = np.asarray(k_lqr)
        a_lin, b_lin, _ = twin.jacobians(point.belief_mean, np.zeros(n), th)
        a = a_lin.copy()
        a[:, lay["handle_position"]] += b_lin @ _remainder_jacobian(model, th, point.belief_mean[lay["handle_position"]], prep.frames[i])
        c_frozen = obs.jacobian(point.belief_mean, th)
        phi = cands.phi[i]

        def f(z, v, th=th):
            return twin.step(z, v + _remainder(model, th, z[lay["handle_position"]]), th)

        ekf = ExtendedKalmanFilter(dim_x=nx, dim_z=obs.ny, dim_u=n)
        ekf.x = np.array(point.belief_mean, dtype=float)
        ekf.P = _from_blocks(pm, prep, i)
        ekf.F = a
        ekf.Q = model.process_noise_cov(th)
        ekf.predict_x = lambda u, f=f, ekf=ekf: setattr(ekf, "x", f(ekf.x, u))  # nonlinear mean, frozen F
        x = np.array(point.state, dtype=float)
        task = var = 0.0
        for k in range(hor + 1):
            ekf.update(obs.observe(x, th), lambda z: c_frozen, lambda z, th=th: obs.observe(z, th),
                       R=obs.noise_cov(ekf.x, th, phi))
            dr = (x[rpos] - x_ref[rpos])[:3]
            p_rr = ekf.P[rpos, rpos]
            u_dir = prep.direction_robot[:3]
            lam = w.variance_lateral
            task += sw[k] * float(dr @ dr)
            var += sw[k] * (lam * float(np.trace(p_rr)) + (1 - lam) * float(u_dir @ p_rr @ u_dir))
            if k == hor:
                break
            alpha = pm.phases.uncertainty.factor(float(np.mean(np.diag(ekf.P)[rpos])))
            u = np.clip(u_ref - alpha * (k_lqr @ (ekf.x - x_ref)), -pm.operator.max_force, pm.operator.max_force)
            ekf.predict(u)
            x = f(x, u)
        costs[i] = (w.task_error * task + w.belief_variance * var
                    + w.assist_strength * prep.assist_cost[0, i] * float(np.sum(sw))
                    + w.cue_cost * prep.cue_cost[i] * float(np.sum(sw)) + w.assist_change * prep.change_cost[i])
    return costs


def _snapshot_path(params, gains, cfg, lead, point, reps):
    """CPU and wall times [ms] of decide(TaskSnapshot) every 0.5 s (simulated) on the benchmark's
    state: the mapping {W} -> {B}, the tracker's 50 covariance steps and the decision. The
    threshold is set out of reach so that nothing is committed and every call sees the same
    candidate set (the cost of a decision, not of the ledger's history)."""
    from teleonudge.leader.config import ChoiceRule
    from teleonudge.leader.stackelberg import StackelbergLeader
    from teleonudge.models.vocabulary import TaskSnapshot

    snap_lead = StackelbergLeader(params, gains, dataclasses.replace(cfg, choice=ChoiceRule(min_improvement=1e12)))
    lay = lead.design.layout
    x = point.state
    rot = snap_lead.mapper.rot_wb
    p_wb = snap_lead.mapper.p_wb

    def snapshot(t):
        return TaskSnapshot(t=t, task=gains.task, phase=point.phase, ee_position=rot @ x[lay["robot_position"]] + p_wb,
                            ee_twist=np.concatenate([rot @ x[lay["robot_velocity"]], np.zeros(3)]),
                            handle_position=x[lay["handle_position"]],
                            handle_twist=np.concatenate([x[lay["handle_velocity"]], np.zeros(3)]),
                            target="peg", target_pose=np.concatenate([rot @ point.target + p_wb, [1.0, 0.0, 0.0, 0.0]]),
                            assist=point.assist)

    snap_lead.decide(snapshot(0.0))  # warm-up (the tracker's kernel)
    cpu, wall = [], []
    for k in range(1, reps + 1):
        s = snapshot(0.5 * k)
        t0, c0 = time.perf_counter(), time.thread_time()
        snap_lead.decide(s)
        cpu.append((time.thread_time() - c0) * 1e3)
        wall.append((time.perf_counter() - t0) * 1e3)
    return cpu, wall


def _assist(v):
    from teleonudge.models.vocabulary import AssistParams

    return AssistParams.from_vector(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer candidates and repeats (smoke test)")
    args = ap.parse_args(argv)
    pinned = _pin_one_core()
    from teleonudge.follower.lqg import TaskPhases, derive_gains
    from teleonudge.leader import kernels
    from teleonudge.leader.bilevel import BilevelLeader
    from teleonudge.leader.config import CandidateGrid, LeaderConfig
    from teleonudge.leader.prediction import CandidateSet
    from teleonudge.leader.stackelberg import StackelbergLeader
    from teleonudge.leader.tracker import prior_covariance
    from teleonudge.follower.operator import OperatorParams
    from teleonudge.models.params import TeleopParams
    from teleonudge.models.vocabulary import AssistParams

    params = TeleopParams.from_config("teleop")
    operating = AssistParams(0.5, 1.5, 0.5, 0.0)
    grid = CandidateGrid(guidance_scale=(-0.5, 0.0, 0.5, 1.0), workspace_scale=(-0.5, 0.0, 0.5, 1.0),
                         haptic_resistance_scale=(0.0, 0.5), insertion_helper_gain=(0.0,),
                         cues=("distance", "alignment_linear"), max_new_cues=2)
    if args.quick:
        grid = dataclasses.replace(grid, guidance_scale=(0.0, 0.5), workspace_scale=(0.0, 0.5))
    cfg = LeaderConfig.default()
    cfg = dataclasses.replace(cfg, candidates=grid)
    if args.quick:
        cfg = dataclasses.replace(cfg, bilevel=dataclasses.replace(cfg.bilevel, segments=2, max_iter=10))
    # gains at exactly the candidate assistance values (so the GainSet and dlqr agree)
    probe = StackelbergLeader.__new__(StackelbergLeader)
    probe.config, probe.ranges = cfg, __import__("teleonudge.models.vocabulary", fromlist=["AssistRanges"]).AssistRanges.default()
    assists = StackelbergLeader.assist_grid(probe, operating)
    phases = TaskPhases.from_config("insertion")
    t_g = time.perf_counter()
    gains = derive_gains(params, phases, [AssistParams.from_vector(a) for a in assists])
    gains_s = time.perf_counter() - t_g
    lead = StackelbergLeader(params, gains, cfg)
    d = lead.design
    target = np.array([0.60, 0.08, 0.12])
    x0 = d.rest_state(d.theta(operating, target), np.array([0.0, 0.0, 0.0]))
    x0[d.layout["handle_velocity"]] = [0.05, 0.02, -0.03]
    cov = prior_covariance(d, OperatorParams())
    point = lead.point(0.0, x0, "approach", target, operating, belief_cov=cov)
    load_before = os.getloadavg()
    dec = lead.evaluate(point)  # warm-up (numba compiles or loads its cache)
    n_cand = dec.candidates.size
    reps = 5 if args.quick else 40
    times, cpu, prep_ms, roll_ms = [], [], [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.thread_time()
        dec = lead.evaluate(point)
        cpu.append((time.thread_time() - c0) * 1e3)
        times.append((time.perf_counter() - t0) * 1e3)
        prep_ms.append(dec.nudge.diagnostics["timing_ms"]["prepare"])
        roll_ms.append(dec.nudge.diagnostics["timing_ms"]["rollout"])
    ours_med, ours_min = float(np.median(times)), float(np.min(times))
    snap_cpu, snap_wall = _snapshot_path(params, gains, cfg, lead, point, reps)
    # naive: the same candidates, one at a time
    cands: CandidateSet = dec.candidates
    naive_reps = 1 if not args.quick else 1
    naive_t = []
    for _ in range(naive_reps):
        t0 = time.perf_counter()
        naive_costs = naive_decision(lead, point, cands, dec.new_cues)
        naive_t.append((time.perf_counter() - t0) * 1e3)
    naive_med = float(np.median(naive_t))
    rel = float(np.max(np.abs(naive_costs - dec.result.cost) / np.abs(dec.result.cost)))
    same_choice = int(np.argmin(naive_costs)) == int(np.argmin(dec.result.cost))
    # bilevel
    bil = BilevelLeader(lead)
    bt = []
    for _ in range(2):
        res = bil.solve(point)
        bt.append(res.solve_ms)
    load_after = os.getloadavg()
    print(f"leader decision: N = {n_cand} candidates, H = {cfg.horizon} steps, engine {lead.engine}, {pinned}; "
          f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after")
    print(f"  ours   median {ours_med:8.2f} ms wall, {np.median(cpu):.2f} ms CPU (min wall {ours_min:.2f}; "
          f"prepare {np.median(prep_ms):.2f}, rollout {np.median(roll_ms):.2f})")
    print(f"  snapshot path (mapping + tracker over 0.5 s + decision): median {np.median(snap_wall):.2f} ms wall, "
          f"{np.median(snap_cpu):.2f} ms CPU")
    print(f"  naive  {naive_med:10.1f} ms  (filterpy EKF + python-control dlqr, one candidate at a time)")
    print(f"  speedup {naive_med / ours_med:7.1f}x; same argmin: {same_choice}; max relative cost difference {rel:.2e}")
    print(f"  bilevel solve median {np.median(bt):.1f} ms ({res.status}, {res.iterations} iterations, "
          f"cost {res.cost:.6g} vs discrete {res.warm_cost:.6g}); gains derived in {gains_s:.1f} s (setup)")
    versions = {"python": platform.python_version()}
    for pkg in ("numpy", "numba", "casadi", "filterpy", "control", "scipy"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    figures = {
        "decision_ms": round(ours_med, 3),
        "naive_decision_ms": round(naive_med, 1),
        "speedup": round(naive_med / ours_med, 1),
        "bilevel_solve_ms": round(float(np.median(bt)), 1),
        "decision_min_ms": round(ours_min, 3),
        "decision_cpu_ms": round(float(np.median(cpu)), 3),  # thread CPU time: robust on a shared machine
        "snapshot_decision_ms": round(float(np.median(snap_wall)), 3),
        "snapshot_decision_cpu_ms": round(float(np.median(snap_cpu)), 3),
        "load_average": [round(load_before[0], 2), round(load_after[0], 2)],
        "prepare_ms": round(float(np.median(prep_ms)), 3),
        "rollout_ms": round(float(np.median(roll_ms)), 3),
        "n_candidates": int(n_cand),
        "horizon": int(cfg.horizon),
        "engine": lead.engine,
        "naive_max_relative_cost_difference": float(f"{rel:.3g}"),
        "same_choice": bool(same_choice),
        "quick": bool(args.quick),
    }
    print(json.dumps({"benchmark": "leader", "figures": figures,
                      "peer": "per-candidate loop: filterpy ExtendedKalmanFilter + python-control dlqr", "versions": versions}))
    return 0 if kernels is not None else 1


if __name__ == "__main__":
    sys.exit(main())
