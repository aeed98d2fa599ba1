"""Compiled form (numba) of the batched rollout of :mod:`teleonudge.leader.prediction`.

The same arithmetic as ``_rollout_numpy``, in the same order and the same batch-last layout,
but fused into loops whose innermost index runs over the candidates' axes (contiguous, so the
compiler vectorises them) without temporaries: numpy spends most of its time allocating and
walking small arrays, ~40 array operations per step. Tests require agreement with the numpy
engine to round-off. numba is a core dependency (it also compiles the plant loop); if it cannot be imported the
leader falls back to the numpy engine.
"""

from __future__ import annotations

import numpy as np

try:  # pragma: no cover - exercised when numba is installed
    import numba

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    _HAVE_NUMBA = False

__all__ = ["available", "rollout_numba"]

#: Candidates per chunk (a chunk's covariance blocks stay in the L1/L2 cache).
CHUNK = 64


def available() -> bool:
    """True if numba can be imported."""
    return _HAVE_NUMBA


def rollout_numba(p) -> dict[str, np.ndarray]:
    """Run a :class:`~teleonudge.leader.prediction.Prepared` with the compiled kernel."""
    if not _HAVE_NUMBA:
        raise ImportError("the numba engine needs numba (it is a core dependency of teleonudge: pip install numba)")
    m, nc, n = p.m, p.n_candidates, p.n
    groups = len(p.dyn_rows)
    rmax = max(len(r) for r, _ in p.dyn_rows)
    tmax = max(len(s) for _, s in p.dyn_rows)
    dyn_rows = np.full((groups, rmax), -1, dtype=np.int64)
    dyn_srcs = np.zeros((groups, tmax), dtype=np.int64)
    dyn_nrows = np.zeros(groups, dtype=np.int64)
    ns = p.w_lin[0].shape[0]
    w_lin = np.zeros((ns, groups, rmax, tmax, nc, n))
    w_cov = np.zeros((ns, groups, rmax, tmax, nc, n))
    for g, ((rows, srcs), wl, wc) in enumerate(zip(p.dyn_rows, p.w_lin, p.w_cov)):
        dyn_rows[g, : len(rows)] = rows
        dyn_srcs[g, : len(srcs)] = srcs
        dyn_nrows[g] = len(rows)
        w_lin[:, g, : len(rows), : len(srcs)] = wl
        w_cov[:, g, : len(rows), : len(srcs)] = wc
    hor = p.steps
    out_task = np.empty((nc, hor + 1))
    out_var = np.empty((nc, hor + 1))
    out_trace = np.empty((nc, hor + 1))
    out_alpha = np.empty((nc, hor + 1))
    out_robot = np.empty((hor + 1, nc, n))
    out_u = np.empty((nc, hor, n))
    final = np.empty((nc, n))
    uu = nc * n

    def flat(a: np.ndarray) -> np.ndarray:  # (..., N, n) -> (..., U), contiguous
        return np.ascontiguousarray(a).reshape(a.shape[:-2] + (uu,))

    _kernel(
        p.seg_of_step.astype(np.int64), dyn_rows, dyn_srcs, dyn_nrows,
        p.shift_dst.astype(np.int64), p.shift_src.astype(np.int64),
        flat(w_lin), flat(w_cov), flat(p.b_in), flat(p.c0), flat(p.q),
        flat(p.target_frame), flat(p.guidance_gain), p.guidance_sat.astype(float),
        p.group_of_axis.astype(np.int64), p.obs_handle_var.astype(float), int(p.obs_r_index),
        flat(p.cue_info), np.ascontiguousarray(p.cue_dist_weight, dtype=float), flat(p.cue_dist_dir),
        np.ascontiguousarray(p.cue_align), p.vis_trans.astype(np.bool_), p.vis_const_var.astype(float),
        float(p.vis_std0), float(p.vis_std1), float(p.dist_eps), flat(p.target_robot),
        flat(p.gain), flat(p.x_ref), np.ascontiguousarray(p.u_ref),
        float(p.max_force), float(p.alpha_kappa), float(p.alpha_sigma_ref),
        int(p.reaction_steps), np.ascontiguousarray(p.pending), np.ascontiguousarray(p.frames),
        flat(p.state0), flat(p.belief0), flat(p.cov0),
        bool(p.unbiased), flat(p.ref_robot), flat(p.var_weights),
        out_task, out_var, out_trace, out_alpha, out_robot, out_u, final,
    )
    return {"task": out_task, "var": out_var, "trace": out_trace, "alpha": out_alpha, "robot": out_robot,
            "commands": out_u, "final_var": final}


def _kernel_py(seg, dyn_rows, dyn_srcs, dyn_nrows, shift_dst, shift_src, w_lin, w_cov, b_in, c0, q,
               target_frame, guidance_gain, guidance_sat, group_of_axis, obs_handle_var, ri,
               cue_info, cue_dist_weight, cue_dist_dir, cue_align, vis_trans, vis_const_var,
               vis_std0, vis_std1, dist_eps, target_robot, gain, x_ref, u_ref, max_force, kappa, sigma_ref,
               reaction_steps, pending, frames, state0, belief0, cov0, unbiased, ref_robot, var_weights,
               out_task, out_var, out_trace, out_alpha, out_robot, out_u, final):  # pragma: no cover - compiled
    # Layout: every per-axis quantity is flattened to U = N * n (index i = c * n + a), the batch
    # index last. Candidates are independent, so they are processed in chunks of CH candidates
    # over the whole horizon: a chunk's arrays stay in cache and the innermost loops run over
    # the chunk's contiguous axes (vectorised by the compiler).
    m = state0.shape[0]
    nc = frames.shape[0]
    n = frames.shape[1]
    groups = dyn_rows.shape[0]
    tmax = dyn_srcs.shape[1]
    hor = out_task.shape[1] - 1
    nsh = shift_dst.shape[0]
    ngroups = 0
    for a in range(n):
        if group_of_axis[a] + 1 > ngroups:
            ngroups = group_of_axis[a] + 1
    ch = CHUNK
    chu = ch * n
    cov = np.empty((m, m, chu))
    nxt_cov = np.empty((m, m, chu))
    dev = np.empty((m, chu))
    fbv = np.empty((n, chu))
    left = np.empty((m, m, chu))
    k1 = np.empty((m, chu))
    row = np.empty((m, chu))
    world = np.empty((m, chu))
    belief = np.empty((m, chu))
    nxt = np.empty((m, chu))
    rv = np.empty(chu)
    info = np.empty(chu)
    z = np.empty(chu)
    nu_h = np.empty(chu)
    alpha = np.empty(ch)
    u = np.empty(chu)
    u_f = np.empty(chu)
    force = np.empty(chu)
    queue = np.empty((max(reaction_steps, 1), ch, n))
    for cs in range(0, nc, ch):
        ce = min(cs + ch, nc)
        ncl = ce - cs
        i0 = cs * n
        nul = ncl * n
        for r in range(m):
            for i in range(nul):
                world[r, i] = state0[r, i0 + i]
                belief[r, i] = belief0[r, i0 + i]
            for j in range(m):
                for i in range(nul):
                    cov[r, j, i] = cov0[r, j, i0 + i]
        for h in range(reaction_steps):
            for c in range(ncl):
                for o in range(n):
                    queue[h, c, o] = pending[h, cs + c, o]
        qhead = 0
        for k in range(hor + 1):
            s = seg[k]
            prior = world if unbiased else belief
            # ---- visual variance at the prior mean; equivalent measurement --------------
            for c in range(ncl):
                acc = 0.0
                for a in range(n):
                    if vis_trans[a]:
                        d = prior[ri, c * n + a] - target_robot[i0 + c * n + a]
                        acc += d * d
                dist_b = np.sqrt(acc + dist_eps * dist_eps)
                lin = (vis_std0 + vis_std1 * dist_b) ** 2
                for a in range(n):
                    i = c * n + a
                    rv[i] = lin if vis_trans[a] else vis_const_var[a]
                    info[i] = 1.0 / rv[i] + cue_info[i0 + i]
                if not unbiased:
                    acc = 0.0
                    for a in range(n):
                        if vis_trans[a]:
                            d = world[ri, c * n + a] - target_robot[i0 + c * n + a]
                            acc += d * d
                    dist_w = np.sqrt(acc + dist_eps * dist_eps)
                    for a in range(n):
                        i = c * n + a
                        dy = world[ri, i] - belief[ri, i]
                        al = 0.0
                        for b in range(n):
                            al += cue_align[cs + c, a, b] * (world[ri, c * n + b] - belief[ri, c * n + b])
                        g = dy / rv[i] + al
                        g = g + (cue_dist_weight[cs + c] * (dist_w - dist_b)) * cue_dist_dir[i0 + i]
                        z[i] = g / info[i]
                        nu_h[i] = world[0, i] - belief[0, i]
            # ---- update 1: handle position (state 0) --------------------------------------
            for r in range(m):
                for i in range(nul):
                    row[r, i] = cov[0, r, i]
            for i in range(nul):
                rv[i] = 1.0 / (row[0, i] + obs_handle_var[i % n])  # rv is free again here
            for r in range(m):
                for i in range(nul):
                    k1[r, i] = cov[r, 0, i] * rv[i]
            if not unbiased:
                for r in range(m):
                    for i in range(nul):
                        belief[r, i] = belief[r, i] + k1[r, i] * nu_h[i]
                for i in range(nul):
                    z[i] = z[i] - k1[ri, i] * nu_h[i]
            for r in range(m):
                for j in range(m):
                    for i in range(nul):
                        cov[r, j, i] = cov[r, j, i] - k1[r, i] * row[j, i]
            # ---- update 2: delayed robot pose (state ri), equivalent information -------
            for r in range(m):
                for i in range(nul):
                    row[r, i] = cov[ri, r, i]
            for i in range(nul):
                rv[i] = 1.0 / (row[ri, i] + 1.0 / info[i])
            for r in range(m):
                for i in range(nul):
                    k1[r, i] = cov[r, ri, i] * rv[i]
            if not unbiased:
                for r in range(m):
                    for i in range(nul):
                        belief[r, i] = belief[r, i] + k1[r, i] * z[i]
            for r in range(m):
                for j in range(m):
                    for i in range(nul):
                        cov[r, j, i] = cov[r, j, i] - k1[r, i] * row[j, i]
            # ---- stage ---------------------------------------------------------------------
            for c in range(ncl):
                t_acc = 0.0
                v_acc = 0.0
                w_acc = 0.0
                p_acc = 0.0
                for a in range(n):
                    i = c * n + a
                    pv = cov[2, 2, i]
                    p_acc += pv
                    w_acc += var_weights[i0 + i] * pv
                    if vis_trans[a]:
                        d = world[2, i] - ref_robot[s, i0 + i]
                        t_acc += d * d
                        v_acc += pv
                    out_robot[k, cs + c, a] = world[2, i]
                out_task[cs + c, k] = t_acc
                out_var[cs + c, k] = w_acc
                out_trace[cs + c, k] = v_acc
                alpha[c] = 1.0 / (1.0 + kappa * (p_acc / n) / (sigma_ref * sigma_ref))
                out_alpha[cs + c, k] = alpha[c]
            if k == hor:
                break
            # ---- follower command (handle coordinates) ------------------------------------
            src = world if unbiased else belief
            for j in range(m):
                xr_row = x_ref[s, j, i0 : i0 + nul]
                for i in range(nul):
                    dev[j, i] = src[j, i] - xr_row[i]
            for o in range(n):
                for i in range(nul):
                    fbv[o, i] = 0.0
                for j in range(m):
                    g_row = gain[s, o, j, i0 : i0 + nul]
                    for i in range(nul):
                        fbv[o, i] = fbv[o, i] + g_row[i] * dev[j, i]
            for c in range(ncl):
                for o in range(n):
                    fb = 0.0
                    for a in range(n):
                        fb += fbv[o, c * n + a]
                    v = u_ref[s, cs + c, o] - alpha[c] * fb
                    if v > max_force:
                        v = max_force
                    elif v < -max_force:
                        v = -max_force
                    u[c * n + o] = v
            if reaction_steps > 0:
                for c in range(ncl):
                    for o in range(n):
                        tmp = queue[qhead, c, o]
                        queue[qhead, c, o] = u[c * n + o]
                        u[c * n + o] = tmp
                qhead = (qhead + 1) % reaction_steps
            for c in range(ncl):
                for o in range(n):
                    out_u[cs + c, k, o] = u[c * n + o]
                for a in range(n):
                    acc = 0.0
                    for b in range(n):
                        acc += frames[cs + c, b, a] * u[c * n + b]
                    u_f[c * n + a] = acc
            # ---- predict: world (and belief) share the model ------------------------------
            for which in range(2):
                if which == 1 and unbiased:
                    break
                x = world if which == 0 else belief
                for i in range(nul):
                    force[i] = u_f[i]
                for c in range(ncl):
                    for gi in range(ngroups):
                        sat = np.inf
                        acc = 0.0
                        for a in range(n):
                            if group_of_axis[a] == gi:
                                sat = guidance_sat[a]
                                e = target_frame[s, i0 + c * n + a] - x[0, c * n + a]
                                acc += e * e
                        if sat == np.inf:
                            continue
                        sig = 1.0 / np.sqrt(1.0 + acc / (sat * sat))
                        for a in range(n):
                            if group_of_axis[a] == gi:
                                i = c * n + a
                                e = target_frame[s, i0 + i] - x[0, i]
                                force[i] = force[i] - guidance_gain[s, i0 + i] * e * (1.0 - sig)
                for g in range(groups):
                    for rr in range(dyn_nrows[g]):
                        r = dyn_rows[g, rr]
                        for i in range(nul):
                            acc = w_lin[s, g, rr, 0, i0 + i] * x[dyn_srcs[g, 0], i]
                            for t in range(1, tmax):
                                acc = acc + w_lin[s, g, rr, t, i0 + i] * x[dyn_srcs[g, t], i]
                            if r < 4:
                                acc = acc + b_in[s, r, i0 + i] * force[i] + c0[s, r, i0 + i]
                            nxt[r, i] = acc
                for h in range(nsh):
                    for i in range(nul):
                        nxt[shift_dst[h], i] = x[shift_src[h], i]
                for r in range(m):
                    for i in range(nul):
                        x[r, i] = nxt[r, i]
            # ---- predict: covariance, A P A^T + Q (sparse rows, batch innermost) -------------
            # P is symmetric: L = A_dyn P only for the dynamic rows; P'[dyn, dyn] = L A_dyn^T;
            # P'[dyn, shift] = L[:, src(shift)] (and its transpose); P'[shift, shift] = P[src, src]
            for g in range(groups):
                for rr in range(dyn_nrows[g]):
                    r = dyn_rows[g, rr]
                    s0 = dyn_srcs[g, 0]
                    w0 = w_cov[s, g, rr, 0, i0 : i0 + nul]
                    for j in range(m):
                        out_row = left[r, j, :nul]
                        c_row = cov[s0, j, :nul]
                        for i in range(nul):
                            out_row[i] = w0[i] * c_row[i]
                        for t in range(1, tmax):
                            wt_ = w_cov[s, g, rr, t, i0 : i0 + nul]
                            c_row = cov[dyn_srcs[g, t], j, :nul]
                            for i in range(nul):
                                out_row[i] = out_row[i] + wt_[i] * c_row[i]
            for h1 in range(nsh):
                for h2 in range(nsh):
                    for i in range(nul):
                        nxt_cov[shift_dst[h1], shift_dst[h2], i] = cov[shift_src[h1], shift_src[h2], i]
            for g2 in range(groups):
                for r2r in range(dyn_nrows[g2]):
                    r2 = dyn_rows[g2, r2r]
                    for h in range(nsh):
                        for i in range(nul):
                            v = left[r2, shift_src[h], i]
                            nxt_cov[r2, shift_dst[h], i] = v
                            nxt_cov[shift_dst[h], r2, i] = v
                    for g in range(groups):
                        for rr in range(dyn_nrows[g]):
                            col = dyn_rows[g, rr]
                            out_row = nxt_cov[r2, col, :nul]
                            w0 = w_cov[s, g, rr, 0, i0 : i0 + nul]
                            l_row = left[r2, dyn_srcs[g, 0], :nul]
                            for i in range(nul):
                                out_row[i] = w0[i] * l_row[i]
                            for t in range(1, tmax):
                                wt_ = w_cov[s, g, rr, t, i0 : i0 + nul]
                                l_row = left[r2, dyn_srcs[g, t], :nul]
                                for i in range(nul):
                                    out_row[i] = out_row[i] + wt_[i] * l_row[i]
            for r in range(4):
                for j in range(4):
                    for i in range(nul):
                        nxt_cov[r, j, i] = nxt_cov[r, j, i] + q[s, r, j, i0 + i]
            swap = cov
            cov = nxt_cov
            nxt_cov = swap
        for c in range(ncl):
            for a in range(n):
                final[cs + c, a] = cov[2, 2, c * n + a]


_kernel = numba.njit(cache=True, error_model="numpy", fastmath={"contract"})(_kernel_py) if _HAVE_NUMBA else None
