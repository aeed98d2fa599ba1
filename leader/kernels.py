"""Compiled forms (numba) of the leader's inner loops: the batched rollout of
:mod:`teleonudge.leader.prediction` and the belief tracker's covariance steps.

The rollout performs the arithmetic of ``_rollout_numpy`` in the same batch-last layout (every
per-axis quantity flattened to U = N n lanes), fused into loops whose innermost index runs over
the lanes of a chunk of candidates (contiguous 1-D row views, so the compiler vectorises them)
without temporaries — numpy spends most of its time allocating and walking small arrays. Three
rearrangements, exact up to round-off:

* the per-axis covariance block is symmetric and stored packed (m(m+1)/2 rows of U lanes);
* the two scalar measurement updates of a step (handle position, delayed robot pose) are one
  rank-2 update P - a a^T/s1 - b b^T/s2 (a = P e_0, b = (P - a a^T/s1) e_ri);
* dynamic rows with three sources are summed in one pass, and the command is K mu - (K x_ref)
  with K x_ref per segment from the wrapper.

Tests require agreement with the numpy engine (1e-12) and with the per-candidate loop (1e-10).
The tracker's kernel (:func:`riccati_steps_numba`) uses A and C as sparse rows. numba is a core
dependency (it also compiles the plant loop); if it cannot be imported the leader falls back to
numpy. Kernels are cached on disk (``cache=True``): the first process after an edit of this file
compiles them (~10-20 s), later ones load them.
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


def packed_index(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Packed storage of a symmetric (m, m) block: the (m, m) table of entry indices and the
    row/column of each of the m(m+1)/2 entries (row <= column)."""
    rows, cols = np.triu_indices(m)
    table = np.empty((m, m), dtype=np.int64)
    table[rows, cols] = np.arange(rows.size)
    table[cols, rows] = np.arange(rows.size)
    return table, rows.astype(np.int64), cols.astype(np.int64)


def rollout_numba(p, chunk: int = CHUNK) -> dict[str, np.ndarray]:
    """Run a :class:`~teleonudge.leader.prediction.Prepared` with the compiled kernel."""
    if not _HAVE_NUMBA:
        raise ImportError("the numba engine needs numba (it is a core dependency of teleonudge: pip install numba)")
    m, nc, n = p.m, p.n_candidates, p.n
    dyn_r = np.array([r for rows, _ in p.dyn_rows for r in rows], dtype=np.int64)
    dyn_src = np.array([srcs for rows, srcs in p.dyn_rows for _ in rows], dtype=np.int64)
    uu = nc * n

    def flat(a: np.ndarray) -> np.ndarray:  # (..., N, n) -> (..., U), contiguous (a view if it is already)
        return np.ascontiguousarray(a).reshape(a.shape[:-2] + (uu,))

    wl = p.w_lin[0] if len(p.w_lin) == 1 else np.concatenate(p.w_lin, axis=1)  # (S, nd, T, N, n)
    wc = p.w_cov[0] if len(p.w_cov) == 1 else np.concatenate(p.w_cov, axis=1)
    pk, pk_row, pk_col = packed_index(m)
    cov0 = flat(p.cov0)[pk_row, pk_col]  # (m(m+1)/2, U)
    hor = p.steps
    out_task = np.empty((nc, hor + 1))
    out_var = np.empty((nc, hor + 1))
    out_trace = np.empty((nc, hor + 1))
    out_alpha = np.empty((nc, hor + 1))
    out_robot = np.empty((hor + 1, nc, n))
    out_u = np.empty((nc, hor, n))
    final = np.empty((nc, n))
    _kernel(
        p.seg_of_step.astype(np.int64), dyn_r, dyn_src, flat(wl), flat(wc),
        p.shift_dst.astype(np.int64), p.shift_src.astype(np.int64), pk, pk_row, pk_col,
        flat(p.b_in), flat(p.c0), flat(p.q),
        flat(p.target_frame), flat(p.guidance_gain), p.guidance_sat.astype(float),
        p.group_of_axis.astype(np.int64), p.obs_handle_var.astype(float), int(p.obs_r_index),
        np.ascontiguousarray(np.einsum("sojca,sjca->soca", p.gain, p.x_ref)).reshape(p.gain.shape[0], n, uu),
        flat(p.cue_info), np.ascontiguousarray(p.cue_dist_weight, dtype=float), flat(p.cue_dist_dir),
        np.ascontiguousarray(p.cue_align), p.vis_trans.astype(np.bool_), p.vis_const_var.astype(float),
        float(p.vis_std0), float(p.vis_std1), float(p.dist_eps), flat(p.target_robot),
        flat(p.gain), flat(p.x_ref), np.ascontiguousarray(p.u_ref),
        float(p.max_force), float(p.alpha_kappa), float(p.alpha_sigma_ref),
        int(p.reaction_steps), np.ascontiguousarray(p.pending), np.ascontiguousarray(p.frames),
        flat(p.state0), flat(p.belief0), cov0,
        bool(p.unbiased), flat(p.ref_robot), flat(p.var_weights), int(chunk),
        out_task, out_var, out_trace, out_alpha, out_robot, out_u, final,
    )
    return {"task": out_task, "var": out_var, "trace": out_trace, "alpha": out_alpha, "robot": out_robot,
            "commands": out_u, "final_var": final}


def _rollout_kernel(seg, dyn_r, dyn_src, wl, wc, shift_dst, shift_src, pk, pk_row, pk_col, b_in, c0, q,
                    target_frame, guidance_gain, guidance_sat, group_of_axis, obs_handle_var, ri,
                    k_xref, cue_info, cue_dist_weight, cue_dist_dir, cue_align, vis_trans, vis_const_var,
                    vis_std0, vis_std1, dist_eps, target_robot, gain, x_ref, u_ref, max_force, kappa, sigma_ref,
                    reaction_steps, pending, frames, state0, belief0, cov0, unbiased, ref_robot, var_weights, chunk,
                    out_task, out_var, out_trace, out_alpha, out_robot, out_u, final):  # pragma: no cover - compiled
    m = state0.shape[0]
    nc = frames.shape[0]
    n = frames.shape[1]
    nd = dyn_r.shape[0]
    nt = dyn_src.shape[1]
    npk = pk_row.shape[0]
    hor = out_task.shape[1] - 1
    nsh = shift_dst.shape[0]
    ngroups = 0
    for a in range(n):
        if group_of_axis[a] + 1 > ngroups:
            ngroups = group_of_axis[a] + 1
    ch = chunk
    chu = ch * n
    cov = np.empty((npk, chu))
    nxt_cov = np.empty((npk, chu))
    left = np.empty((nd, m, chu))
    av = np.empty((m, chu))
    bv = np.empty((m, chu))
    ka = np.empty((m, chu))
    kb = np.empty((m, chu))
    fbv = np.empty((n, chu))
    world = np.empty((m, chu))
    belief = np.empty((m, chu))
    nxt = np.empty((m, chu))
    hv = np.empty(chu)
    rv = np.empty(chu)
    info = np.empty(chu)
    s1i = np.empty(chu)
    s2i = np.empty(chu)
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
        for i in range(nul):
            hv[i] = obs_handle_var[i % n]
        for r in range(m):
            for i in range(nul):
                world[r, i] = state0[r, i0 + i]
                belief[r, i] = belief0[r, i0 + i]
        for e in range(npk):
            for i in range(nul):
                cov[e, i] = cov0[e, i0 + i]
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
            # ---- the two scalar updates (handle position, delayed robot pose), fused ------
            # a = P e_0, s1 = a_0 + r_h; b = (P - a a^T/s1) e_ri, s2 = b_ri + 1/info;
            # P <- P - a a^T/s1 - b b^T/s2 (exactly the two sequential Kalman updates)
            a0 = av[0]
            for i in range(nul):
                s1i[i] = 1.0 / (cov[pk[0, 0], i] + hv[i])
            kri = ka[ri]
            for i in range(nul):
                kri[i] = cov[pk[0, ri], i] * s1i[i]
            for r in range(m):
                c0r = cov[pk[0, r]]
                c1r = cov[pk[ri, r]]
                ar = av[r]
                kar = ka[r]
                br = bv[r]
                for i in range(nul):
                    x0 = c0r[i]
                    ar[i] = x0
                    kar[i] = x0 * s1i[i]
                    br[i] = c1r[i] - kri[i] * x0
            bri = bv[ri]
            for i in range(nul):
                s2i[i] = 1.0 / (bri[i] + 1.0 / info[i])
            for r in range(m):
                br = bv[r]
                kbr = kb[r]
                for i in range(nul):
                    kbr[i] = br[i] * s2i[i]
            if not unbiased:
                for r in range(m):
                    for i in range(nul):
                        belief[r, i] = belief[r, i] + ka[r, i] * nu_h[i]
                for i in range(nul):
                    z[i] = z[i] - ka[ri, i] * nu_h[i]
                for r in range(m):
                    for i in range(nul):
                        belief[r, i] = belief[r, i] + kb[r, i] * z[i]
            for e in range(npk):
                ce_ = cov[e]
                kar = ka[pk_row[e]]
                kbr = kb[pk_row[e]]
                aj = av[pk_col[e]]
                bj = bv[pk_col[e]]
                for i in range(nul):
                    ce_[i] = ce_[i] - kar[i] * aj[i] - kbr[i] * bj[i]
            # ---- stage ---------------------------------------------------------------------
            e22 = pk[2, 2]
            for c in range(ncl):
                t_acc = 0.0
                v_acc = 0.0
                w_acc = 0.0
                p_acc = 0.0
                for a in range(n):
                    i = c * n + a
                    pv = cov[e22, i]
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
            # K~ (mu - x_ref) = K~ mu - (K~ x_ref), the second term per segment from the wrapper;
            # four state rows per pass
            for o in range(n):
                fo = fbv[o]
                kr = k_xref[s, o, i0 : i0 + nul]
                for i in range(nul):
                    fo[i] = -kr[i]
                for j in range(0, m - 3, 4):
                    g0 = gain[s, o, j, i0 : i0 + nul]
                    g1 = gain[s, o, j + 1, i0 : i0 + nul]
                    g2 = gain[s, o, j + 2, i0 : i0 + nul]
                    g3 = gain[s, o, j + 3, i0 : i0 + nul]
                    x0_ = src[j]
                    x1_ = src[j + 1]
                    x2_ = src[j + 2]
                    x3_ = src[j + 3]
                    for i in range(nul):
                        fo[i] = fo[i] + g0[i] * x0_[i] + g1[i] * x1_[i] + g2[i] * x2_[i] + g3[i] * x3_[i]
                for j in range(m - m % 4, m):
                    gj = gain[s, o, j, i0 : i0 + nul]
                    xj = src[j]
                    for i in range(nul):
                        fo[i] = fo[i] + gj[i] * xj[i]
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
                for dd in range(nd):
                    r = dyn_r[dd]
                    nr = nxt[r]
                    w0 = wl[s, dd, 0, i0 : i0 + nul]
                    w1 = wl[s, dd, 1, i0 : i0 + nul]
                    w2 = wl[s, dd, 2, i0 : i0 + nul]
                    x0_ = x[dyn_src[dd, 0]]
                    x1_ = x[dyn_src[dd, 1]]
                    x2_ = x[dyn_src[dd, 2]]
                    for i in range(nul):
                        nr[i] = w0[i] * x0_[i] + w1[i] * x1_[i] + w2[i] * x2_[i]
                    for t in range(3, nt):
                        wt_ = wl[s, dd, t, i0 : i0 + nul]
                        xt_ = x[dyn_src[dd, t]]
                        for i in range(nul):
                            nr[i] = nr[i] + wt_[i] * xt_[i]
                    if r < 4:
                        br_ = b_in[s, r, i0 : i0 + nul]
                        cr_ = c0[s, r, i0 : i0 + nul]
                        for i in range(nul):
                            nr[i] = nr[i] + br_[i] * force[i] + cr_[i]
                for h in range(nsh):
                    nr = nxt[shift_dst[h]]
                    xs = x[shift_src[h]]
                    for i in range(nul):
                        nr[i] = xs[i]
                for r in range(m):
                    xr_ = x[r]
                    nr = nxt[r]
                    for i in range(nul):
                        xr_[i] = nr[i]
            # ---- predict: covariance, A P A^T + Q (packed symmetric, sparse rows) ---------
            # L = A_dyn P (dynamic rows only); P'[dyn, dyn] = L A_dyn^T; P'[dyn, shift] =
            # L[:, src(shift)]; P'[shift, shift] = P[src, src]
            for dd in range(nd):
                w0 = wc[s, dd, 0, i0 : i0 + nul]
                w1 = wc[s, dd, 1, i0 : i0 + nul]
                w2 = wc[s, dd, 2, i0 : i0 + nul]
                for j in range(m):
                    lj = left[dd, j]
                    c0_ = cov[pk[dyn_src[dd, 0], j]]
                    c1_ = cov[pk[dyn_src[dd, 1], j]]
                    c2_ = cov[pk[dyn_src[dd, 2], j]]
                    for i in range(nul):  # three sources fused (fewer loads and stores)
                        lj[i] = w0[i] * c0_[i] + w1[i] * c1_[i] + w2[i] * c2_[i]
                for t in range(3, nt):
                    wt_ = wc[s, dd, t, i0 : i0 + nul]
                    for j in range(m):
                        lj = left[dd, j]
                        c_ = cov[pk[dyn_src[dd, t], j]]
                        for i in range(nul):
                            lj[i] = lj[i] + wt_[i] * c_[i]
            for d1 in range(nd):
                for d2 in range(d1, nd):
                    out_ = nxt_cov[pk[dyn_r[d1], dyn_r[d2]]]
                    w0 = wc[s, d2, 0, i0 : i0 + nul]
                    w1 = wc[s, d2, 1, i0 : i0 + nul]
                    w2 = wc[s, d2, 2, i0 : i0 + nul]
                    l0 = left[d1, dyn_src[d2, 0]]
                    l1 = left[d1, dyn_src[d2, 1]]
                    l2 = left[d1, dyn_src[d2, 2]]
                    for i in range(nul):
                        out_[i] = w0[i] * l0[i] + w1[i] * l1[i] + w2[i] * l2[i]
                    for t in range(3, nt):
                        wt_ = wc[s, d2, t, i0 : i0 + nul]
                        lt = left[d1, dyn_src[d2, t]]
                        for i in range(nul):
                            out_[i] = out_[i] + wt_[i] * lt[i]
                for h in range(nsh):
                    out_ = nxt_cov[pk[dyn_r[d1], shift_dst[h]]]
                    lh = left[d1, shift_src[h]]
                    for i in range(nul):
                        out_[i] = lh[i]
            for h1 in range(nsh):
                for h2 in range(h1, nsh):
                    out_ = nxt_cov[pk[shift_dst[h1], shift_dst[h2]]]
                    c_ = cov[pk[shift_src[h1], shift_src[h2]]]
                    for i in range(nul):
                        out_[i] = c_[i]
            for r in range(4):
                for j in range(r, 4):
                    out_ = nxt_cov[pk[r, j]]
                    qq = q[s, r, j, i0 : i0 + nul]
                    for i in range(nul):
                        out_[i] = out_[i] + qq[i]
            swap = cov
            cov = nxt_cov
            nxt_cov = swap
        for c in range(ncl):
            for a in range(n):
                final[cs + c, a] = cov[e22, c * n + a]


_kernel = numba.njit(cache=True, error_model="numpy", fastmath={"contract"})(_rollout_kernel) if _HAVE_NUMBA else None


# ---- the leader's belief tracker: covariance-only EKF steps with frozen sparse A and C --------


def csr(matrix: np.ndarray, tol: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Compressed sparse rows (row pointers, column indices, values) of a dense matrix."""
    m = np.asarray(matrix, dtype=float)
    rows, cols = np.nonzero(np.abs(m) > tol)
    ptr = np.zeros(m.shape[0] + 1, dtype=np.int64)
    np.add.at(ptr, rows + 1, 1)
    return np.cumsum(ptr), cols.astype(np.int64), np.ascontiguousarray(m[rows, cols])


def riccati_steps_numba(cov: np.ndarray, a: np.ndarray, q: np.ndarray, c: np.ndarray, r: np.ndarray, steps: int,
                        rtol: float) -> tuple[np.ndarray, bool]:
    """:func:`teleonudge.leader.tracker.propagate_covariance` compiled, with A and C as sparse
    rows: returns (P, ok); ok is False if an innovation covariance was not positive definite."""
    if not _HAVE_NUMBA:
        raise ImportError("riccati_steps_numba needs numba")
    ap, ai, av_ = csr(a)
    cp_, ci, cv = csr(c)
    p = np.array(cov, dtype=float)
    ok = _riccati(p, ap, ai, av_, np.ascontiguousarray(q, dtype=float), cp_, ci, cv,
                  np.ascontiguousarray(r, dtype=float), int(steps), float(rtol))
    return p, bool(ok)


def _riccati_py(p, a_ptr, a_idx, a_val, q, c_ptr, c_idx, c_val, r, steps, rtol):  # pragma: no cover - compiled
    nx = p.shape[0]
    ny = r.shape[0]
    ap = np.empty((nx, nx))
    prior = np.empty((nx, nx))
    cp = np.empty((ny, nx))
    s = np.empty((ny, ny))
    x = np.empty((ny, nx))
    for _ in range(steps):
        # predict: prior = A p A^T + Q
        for i in range(nx):
            for j in range(nx):
                ap[i, j] = 0.0
            for kk in range(a_ptr[i], a_ptr[i + 1]):
                k = a_idx[kk]
                v = a_val[kk]
                for j in range(nx):
                    ap[i, j] += v * p[k, j]
        for i in range(nx):
            for j in range(nx):
                acc = q[i, j]
                for kk in range(a_ptr[j], a_ptr[j + 1]):
                    acc += ap[i, a_idx[kk]] * a_val[kk]
                prior[i, j] = acc
        # update: S = C prior C^T + R, X = S^-1 C prior (= K^T), post = prior - X^T C prior
        for i in range(ny):
            for j in range(nx):
                acc = 0.0
                for kk in range(c_ptr[i], c_ptr[i + 1]):
                    acc += c_val[kk] * prior[c_idx[kk], j]
                cp[i, j] = acc
        for i in range(ny):
            for j in range(ny):
                acc = r[i, j]
                for kk in range(c_ptr[j], c_ptr[j + 1]):
                    acc += cp[i, c_idx[kk]] * c_val[kk]
                s[i, j] = acc
        # Cholesky S = L L^T in place (lower triangle)
        for j in range(ny):
            d = s[j, j]
            for k in range(j):
                d -= s[j, k] * s[j, k]
            if not d > 0.0:
                return False
            d = np.sqrt(d)
            s[j, j] = d
            for i in range(j + 1, ny):
                acc = s[i, j]
                for k in range(j):
                    acc -= s[i, k] * s[j, k]
                s[i, j] = acc / d
        for j in range(nx):  # forward and back substitution, column by column
            for i in range(ny):
                acc = cp[i, j]
                for k in range(i):
                    acc -= s[i, k] * x[k, j]
                x[i, j] = acc / s[i, i]
            for i in range(ny - 1, -1, -1):
                acc = x[i, j]
                for k in range(i + 1, ny):
                    acc -= s[k, i] * x[k, j]
                x[i, j] = acc / s[i, i]
        diff = 0.0
        norm = 0.0
        for i in range(nx):
            for j in range(i, nx):
                acc_ij = prior[i, j]
                acc_ji = prior[j, i]
                for k in range(ny):
                    acc_ij -= x[k, i] * cp[k, j]
                    acc_ji -= x[k, j] * cp[k, i]
                v = 0.5 * (acc_ij + acc_ji)
                dv = v - p[i, j]
                w = 2.0 if j > i else 1.0
                diff += w * dv * dv
                norm += w * v * v
                p[i, j] = v
                p[j, i] = v
        if diff <= rtol * rtol * norm:
            break
    return True


_riccati = numba.njit(cache=True, error_model="numpy", fastmath={"contract"})(_riccati_py) if _HAVE_NUMBA else None
