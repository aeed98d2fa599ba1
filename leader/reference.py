"""The leader's prediction model stepped plainly, one candidate at a time, in the model's own
coordinates with the follower's own functions — the specification that the batched rollout of
:mod:`teleonudge.leader.prediction` must reproduce (tests: to 1e-10).

Per step k = 0..H: the follower fuses the noise-free observation y_k = h(x_k)
(:func:`teleonudge.follower.ekf.ekf_update`, C frozen at the decision point, R at the prior
mean), pays the stage cost, commands u_k = clip(u_ref - alpha K (mu - x_ref))
(GainSet.gain, phase_reference), and both its belief (:func:`ekf_predict` with the frozen A)
and the world advance with the same step f(x, u) = f_lin(x, u + F_rem(x)): the model's exact
ZOH with linear guidance plus the held saturation remainder of the guidance.

Only two pieces come from the leader: the task frame of each candidate (which decides which
cross-axis part of the guidance Jacobian the covariance prediction drops) and the per-axis
block-diagonal initial covariance.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from teleonudge.follower.ekf import ekf_predict, ekf_update
from teleonudge.follower.lqg import phase_reference
from teleonudge.models.teleop import TeleopModel

from .prediction import COST_TERMS, CandidateSet, DecisionPoint, Prepared, PredictionModel

__all__ = ["linear_twin", "reference_rollout"]


def linear_twin(model: TeleopModel) -> TeleopModel:
    """The same design model with linear guidance (saturation at infinity): exact ZOH."""
    g = dataclasses.replace(model.params.guidance, saturation_distance=math.inf, angular_saturation=math.inf)
    return TeleopModel(dataclasses.replace(model.params, guidance=g, discretization="auto"))


def _remainder(model: TeleopModel, theta: np.ndarray, x_h: np.ndarray) -> np.ndarray:
    """-s_g k_g e (1 - 1/sqrt(1 + |e|^2/e_sat^2)) per axis group, e = x_t - x_h (handle coords)."""
    n = model.n
    scale = np.array([theta[1]] * min(n, 3) + [1.0] * (n - min(n, 3)))
    rot, off = model.params.axis_rotation(), model.params.axis_offset()
    x_t = rot.T @ (theta[4:] - off) / scale
    e = x_t - x_h
    k = model.axis_constants.guidance_stiffness
    g = model.params.guidance
    out = np.zeros(n)
    for lo, hi in model.axis_groups:
        sat = g.saturation_distance if lo < 3 else g.angular_saturation
        if math.isinf(sat):
            continue
        eg = e[lo:hi]
        sig = 1.0 / math.sqrt(1.0 + float(eg @ eg) / sat**2)
        out[lo:hi] = -theta[0] * k[lo:hi] * eg * (1.0 - sig)
    return out


def _remainder_jacobian(model: TeleopModel, theta: np.ndarray, x_h: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """d F_rem / d x_h at x_h with the cross-axis part in the task frame removed (n, n)."""
    n = model.n
    scale = np.array([theta[1]] * min(n, 3) + [1.0] * (n - min(n, 3)))
    rot, off = model.params.axis_rotation(), model.params.axis_offset()
    e = rot.T @ (theta[4:] - off) / scale - x_h
    k = model.axis_constants.guidance_stiffness
    g = model.params.guidance
    out = np.zeros((n, n))
    for lo, hi in model.axis_groups:
        sat = g.saturation_distance if lo < 3 else g.angular_saturation
        if math.isinf(sat):
            continue
        eg = e[lo:hi]
        s = 1.0 / math.sqrt(1.0 + float(eg @ eg) / sat**2)
        jac = (1.0 - s) * np.eye(hi - lo) + (s**3 / sat**2) * np.outer(eg, eg)
        f = frame[lo:hi, lo:hi]
        kept = f @ np.diag(np.diag(f.T @ jac @ f)) @ f.T
        out[lo:hi, lo:hi] = theta[0] * k[lo] * kept  # d(-s k rho(e))/dx_h = +s k J_rho
    return out


def reference_rollout(pm: PredictionModel, point: DecisionPoint, candidates: CandidateSet, i: int,
                      prep: Prepared | None = None) -> dict[str, object]:
    """Candidate ``i`` stepped plainly: returns ``cost``, ``terms`` (dict of floats),
    ``robot_position`` (H+1, n) in {B}, ``position_variance`` (H+1,), ``commands`` (H, nu)."""
    model, obs, gains = pm.model, pm.observation, pm.gains
    prep = prep if prep is not None else pm.prepare(point, candidates)
    twin = linear_twin(model)
    lay = model.layout
    n, nx = model.n, model.nx
    spec = pm.phases[point.phase]
    frame = prep.frames[i]
    thetas = [model.theta(_assist(candidates.assist[i, s]), point.target) for s in range(len(candidates.segments))]
    phi = candidates.phi[i]
    mu_h0 = point.belief_mean[lay["handle_position"]]
    a_mats, b_mats, q_mats, refs, ks = [], [], [], [], []
    for th in thetas:
        a_lin, b_lin, _ = twin.jacobians(point.belief_mean, np.zeros(n), th)
        jr = _remainder_jacobian(model, th, mu_h0, frame)
        a = a_lin.copy()
        a[:, lay["handle_position"]] += b_lin @ jr
        a_mats.append(a)
        b_mats.append(b_lin)
        q_mats.append(model.process_noise_cov(th))
        refs.append(phase_reference(model, th, spec, point.target))
        ks.append(gains.gain(point.phase, th[:4]))
    c_frozen = obs.jacobian(point.belief_mean, thetas[0])
    # the leader's per-axis block-diagonal initial covariance, back in model coordinates
    cov = _from_blocks(pm, prep, i)
    mean = np.array(point.belief_mean, dtype=float)
    x = np.array(point.state, dtype=float)
    seg = candidates.segment_of_step()
    pending = [np.array(prep.pending[j, i]) for j in range(prep.reaction_steps)]
    unc = pm.phases.uncertainty
    rpos = lay["robot_position"]
    trans = slice(rpos.start, rpos.start + min(n, 3))
    hor = pm.horizon
    robot = np.empty((hor + 1, n))
    pvar = np.empty(hor + 1)
    wvar = np.empty(hor + 1)
    task = np.empty(hor + 1)
    commands = np.empty((hor, n))
    for k in range(hor + 1):
        s = seg[k]
        th = thetas[s]
        r = obs.noise_cov(mean, th, phi)
        upd = ekf_update(mean, cov, obs.observe(x, th), lambda z, th=th: obs.observe(z, th), lambda z: c_frozen, r)
        mean, cov = upd.mean, upd.cov
        x_ref, u_ref = refs[s]
        dr = (x[rpos] - x_ref[rpos])[: min(n, 3)]
        task[k] = float(dr @ dr)
        pvar[k] = float(np.trace(cov[trans, trans]))
        u_dir = prep.direction_robot[: min(n, 3)]
        blk = cov[trans, trans]
        lam = pm.weights.variance_lateral
        wvar[k] = lam * pvar[k] + (1.0 - lam) * float(u_dir @ blk @ u_dir)
        robot[k] = x[rpos]
        if k == hor:
            break
        alpha = 1.0
        if pm.operator.uncertainty_scaling:
            alpha = unc.factor(float(np.mean(np.diag(cov)[rpos])))
        u = np.clip(u_ref - alpha * (ks[s] @ (mean - x_ref)), -pm.operator.max_force, pm.operator.max_force)
        if pending:
            pending.append(u)
            u = pending.pop(0)
        commands[k] = u

        def f(z, v, th=th):
            return twin.step(z, v + _remainder(model, th, z[lay["handle_position"]]), th)

        mean, cov, _ = ekf_predict(mean, cov, u, f, lambda z, v, a=a_mats[s]: a, q_mats[s])
        x = f(x, u)
    w = pm.weights
    sw = prep.step_weights
    terms = {
        "task_error": w.task_error * float(task @ sw),
        "contact_force": 0.0,
        "belief_variance": w.belief_variance * float(wvar @ sw),
        "assist_strength": float(w.assist_strength * np.sum(prep.assist_cost[seg, i] * sw)),
        "cue_cost": float(w.cue_cost * prep.cue_cost[i] * np.sum(sw)),
        "assist_change": float(w.assist_change * prep.change_cost[i]),
    }
    if pm.world is not None and not pm.world.params.environment.is_free_space:
        f = pm.world.contact_force_batch(robot)
        terms["contact_force"] = w.contact_force * float(np.sum(f * f, axis=1) @ sw)
    return {"cost": sum(terms[t] for t in COST_TERMS), "terms": terms, "robot_position": robot,
            "position_variance": pvar, "commands": commands, "nx": nx}


def _assist(v: np.ndarray):
    from teleonudge.models.vocabulary import AssistParams

    return AssistParams.from_vector(v)


def _from_blocks(pm: PredictionModel, prep: Prepared, i: int) -> np.ndarray:
    m, n = pm.m, pm.n
    t = pm.block_transforms(prep.frames[i : i + 1])
    out = np.zeros((m, n, m, n))
    for a in range(m):
        for b in range(m):
            out[a, :, b, :] = t[a][0] @ np.diag(prep.cov0[a, b, i]) @ t[b][0].T
    return out.reshape(m * n, m * n)
