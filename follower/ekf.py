"""EKF belief of the operator (thesis eqs. 4.7–4.10).

A functional core — :func:`ekf_predict`, :func:`ekf_update` and their batched forms — with the
models passed in as callables or matrices, and a thin class :class:`BeliefEKF` that binds them to
the teleoperation and observation models and keeps priors and posteriors for diagnostics (in the
manner of filterpy's ``kalman/EKF.py``). The covariance update is the Joseph form
(I - K C) P (I - K C)^T + K R K^T, which stays symmetric positive semi-definite in floating point.

The information structure phi (which cues are shown) enters only through R(x, theta, phi):
this is how informational nudges shape the belief (4.1.3).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from teleonudge.models.config import ParameterError
from teleonudge.models.observation import ObservationModel
from teleonudge.models.teleop import TeleopModel

__all__ = [
    "UpdateResult",
    "ekf_predict",
    "ekf_update",
    "ekf_predict_batch",
    "ekf_update_batch",
    "BeliefEKF",
]

_LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class UpdateResult:
    """A measurement update: posterior and its diagnostics."""

    mean: np.ndarray  # (nx,)
    cov: np.ndarray  # (nx, nx)
    innovation: np.ndarray  # y - h(x_prior) (ny,)
    innovation_cov: np.ndarray  # S (ny, ny)
    gain: np.ndarray  # K (nx, ny)
    nis: float  # normalised innovation squared, innovation^T S^-1 innovation
    log_likelihood: float  # log N(y; h(x_prior), S)

    @classmethod
    def _of(cls, mean: np.ndarray, cov: np.ndarray, innovation: np.ndarray, innovation_cov: np.ndarray, gain: np.ndarray,
            nis: float, log_likelihood: float) -> UpdateResult:
        """The record built without the frozen dataclass's per-field ``object.__setattr__`` (the
        compiled step's per-call path; no validation either way): the same fields."""
        r = object.__new__(cls)
        r.__dict__.update(mean=mean, cov=cov, innovation=innovation, innovation_cov=innovation_cov, gain=gain, nis=nis,
                          log_likelihood=log_likelihood)
        return r


def ekf_predict(
    mean: np.ndarray,
    cov: np.ndarray,
    u: np.ndarray,
    f: Callable[[np.ndarray, np.ndarray], np.ndarray],
    jac_f: Callable[[np.ndarray, np.ndarray], np.ndarray],
    q: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eqs. 4.7–4.8: mu- = f(mu, u), P- = A P A^T + Q with A = df/dx at (mu, u).

    Returns (mean_prior (nx,), cov_prior (nx, nx), A (nx, nx))."""
    a = jac_f(mean, u)
    prior = f(mean, u)
    p = a @ cov @ a.T + q
    return prior, 0.5 * (p + p.T), a


def ekf_update(
    mean: np.ndarray,
    cov: np.ndarray,
    y: np.ndarray,
    h: Callable[[np.ndarray], np.ndarray],
    jac_h: Callable[[np.ndarray], np.ndarray],
    r: np.ndarray,
) -> UpdateResult:
    """Eqs. 4.9–4.10 with the Joseph-form covariance: C = dh/dx at the prior mean,
    S = C P C^T + R, K = P C^T S^-1 (by Cholesky solves), mu+ = mu- + K (y - h(mu-))."""
    c = jac_h(mean)
    innovation = y - h(mean)
    cp = c @ cov
    s = cp @ c.T + r
    try:
        chol = np.linalg.cholesky(s)  # also the positive-definiteness check and log det S
    except np.linalg.LinAlgError as exc:
        raise ParameterError("innovation covariance S = C P C^T + R is not positive definite (check R)") from exc
    # one solve for both S^-1 C P (-> K = P C^T S^-1, S symmetric) and S^-1 innovation; numpy's
    # LAPACK wrappers, not scipy's, whose array-API layer costs more than the arithmetic here
    w = np.linalg.solve(s, np.column_stack([cp, innovation]))
    gain = w[:, :-1].T
    i_kc = np.eye(cov.shape[0]) - gain @ c
    post = i_kc @ cov @ i_kc.T + gain @ r @ gain.T
    nis = float(innovation @ w[:, -1])
    logdet = 2.0 * float(np.sum(np.log(np.diag(chol))))
    loglik = -0.5 * (nis + logdet + innovation.size * _LOG_2PI)
    return UpdateResult(mean + gain @ innovation, 0.5 * (post + post.T), innovation, s, gain, nis, loglik)


def ekf_predict_batch(
    means: np.ndarray, covs: np.ndarray, means_next: np.ndarray, a: np.ndarray, q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Batched eq. 4.8 for N beliefs at once: covs (N, nx, nx), a (N, nx, nx) or (nx, nx),
    q (N, nx, nx) or (nx, nx); ``means_next`` (N, nx) = f(means, u) computed by the caller
    (e.g. :meth:`TeleopModel.step_batch`). Returns (means_next, covs_next)."""
    p = np.matmul(np.matmul(a, covs), np.swapaxes(a, -1, -2)) + q
    return means_next, 0.5 * (p + np.swapaxes(p, -1, -2))


def ekf_update_batch(
    means: np.ndarray,
    covs: np.ndarray,
    innovations: np.ndarray,
    c: np.ndarray,
    r_diag: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched eqs. 4.9–4.10 (Joseph form) for N beliefs with diagonal R:
    means (N, nx), covs (N, nx, nx), innovations (N, ny), c (N, ny, nx) or (ny, nx),
    r_diag (N, ny). Returns (means, covs, nis (N,))."""
    c = np.broadcast_to(c, (means.shape[0],) + np.shape(c)[-2:])
    pct = np.matmul(covs, np.swapaxes(c, -1, -2))  # P C^T (N, nx, ny)
    s = np.matmul(c, pct)
    idx = np.arange(s.shape[-1])
    s[:, idx, idx] += r_diag
    chol = np.linalg.cholesky(s)
    # K^T = S^-1 C P, via two triangular solves (batched)
    z = np.linalg.solve(chol, np.swapaxes(pct, -1, -2))
    gain = np.swapaxes(np.linalg.solve(np.swapaxes(chol, -1, -2), z), -1, -2)  # (N, nx, ny)
    nx = means.shape[1]
    i_kc = np.eye(nx) - np.matmul(gain, c)
    post = np.matmul(np.matmul(i_kc, covs), np.swapaxes(i_kc, -1, -2))
    post += np.matmul(gain * r_diag[:, None, :], np.swapaxes(gain, -1, -2))
    white = np.linalg.solve(chol, innovations[..., None])[..., 0]
    nis = np.sum(white * white, axis=-1)
    return means + np.einsum("nij,nj->ni", gain, innovations), 0.5 * (post + np.swapaxes(post, -1, -2)), nis


class BeliefEKF:
    """The operator's belief b = (mu, Sigma) over the teleoperation state, bound to a
    :class:`TeleopModel` and an :class:`ObservationModel` at parameters theta and information
    structure phi (both may change between steps). Keeps ``mean_prior``/``cov_prior`` and
    ``mean_post``/``cov_post`` and the last :class:`UpdateResult` for diagnostics."""

    def __init__(
        self,
        model: TeleopModel,
        observation: ObservationModel,
        mean: np.ndarray,
        cov: np.ndarray,
        theta: np.ndarray,
        phi: np.ndarray | None = None,
    ) -> None:
        self.model = model
        self.observation = observation
        self.theta = np.asarray(theta, dtype=float).copy()
        self.phi = observation.phi() if phi is None else np.asarray(phi, dtype=float).copy()
        mean = np.asarray(mean, dtype=float).copy()
        cov = np.asarray(cov, dtype=float).copy()
        if mean.shape != (model.nx,) or cov.shape != (model.nx, model.nx):
            raise ParameterError(f"belief needs mean ({model.nx},) and cov ({model.nx}, {model.nx})")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise ParameterError("belief mean and covariance must be finite")
        self.mean, self.cov = mean, cov
        self.mean_prior, self.cov_prior = mean.copy(), cov.copy()
        self._pending: tuple[np.ndarray, float, float] | None = None
        self.mean_post, self.cov_post = mean.copy(), cov.copy()
        self.last_update: UpdateResult | None = None
        self._q_theta: bytes | None = None
        self._q: np.ndarray | None = None

    # The posterior and the last UpdateResult are diagnostics: the compiled step leaves them in
    # its output block (:func:`compiled_step_block`) and they become arrays (views of it) when
    # first read, not in every step.

    def _set_compiled_update(self, block: np.ndarray, nis: float, log_likelihood: float) -> None:
        """Posterior and update diagnostics are the regions of a compiled step's ``block``."""
        self._pending = (block, nis, log_likelihood)

    def _materialise(self) -> None:
        block, nis, loglik = self._pending  # type: ignore[misc]
        self._pending = None
        nx, ny = self.model.nx, self.observation.ny
        o = step_block_offsets(nx, ny, self.model.nu)
        mean = block[o[0]:o[1]]
        cov = block[o[1]:o[2]].reshape(nx, nx)
        innovation = block[o[2]:o[3]]
        s = block[o[3]:o[4]].reshape(ny, ny)
        gain = block[o[4]:o[5]].reshape(nx, ny)
        self.__dict__["mean_post"], self.__dict__["cov_post"] = mean, cov
        self.__dict__["last_update"] = UpdateResult._of(mean, cov, innovation, s, gain, nis, loglik)

    def _diagnostic(name: str) -> property:  # type: ignore[misc]
        def get(self: BeliefEKF) -> Any:
            if self._pending is not None:
                self._materialise()
            return self.__dict__[name]

        def put(self: BeliefEKF, value: Any) -> None:
            if self._pending is not None:  # the others stay those of the block
                self._materialise()
            self.__dict__[name] = value

        return property(get, put, doc=f"``{name}`` (diagnostics; see the class docstring)")

    mean_post = _diagnostic("mean_post")
    cov_post = _diagnostic("cov_post")
    last_update = _diagnostic("last_update")
    del _diagnostic

    def process_noise(self) -> np.ndarray:
        """Q at the current theta (cached while its assist entries are unchanged: Q is the
        free-space plant's, which reads the assist parameters theta[:4] and not the target, so a
        moving target — a new perception frame — does not cost a Van Loan expm)."""
        key = self.theta[:4].tobytes()
        if self._q is None or key != self._q_theta:
            self._q = self.model.process_noise_cov(self.theta)
            self._q_theta = key
        return self._q

    def predict(self, u: np.ndarray) -> None:
        """Propagate through the dynamics with the operator's own (intended) input u."""
        th = self.theta
        self.mean, self.cov, _ = ekf_predict(
            self.mean,
            self.cov,
            np.asarray(u, dtype=float),
            lambda x, v: self.model.step(x, v, th),
            lambda x, v: self.model.state_jacobian(x, v, th),
            self.process_noise(),
        )
        self.mean_prior, self.cov_prior = self.mean, self.cov  # arrays are replaced, never mutated

    def update(self, y: np.ndarray) -> UpdateResult:
        """Fuse an observation y (ny,), with R evaluated at the prior mean."""
        y = np.asarray(y, dtype=float)
        if y.shape != (self.observation.ny,):
            raise ParameterError(f"observation must have {self.observation.ny} entries, got {y.shape}")
        if not np.all(np.isfinite(y)):
            bad = [self.observation.row_names()[i] for i in np.nonzero(~np.isfinite(y))[0]]
            raise ParameterError(f"observation has non-finite entries: {bad}")
        th, phi = self.theta, self.phi
        r = self.observation.noise_cov(self.mean, th, phi)
        res = ekf_update(
            self.mean,
            self.cov,
            y,
            lambda x: self.observation.observe(x, th),
            lambda x: self.observation.jacobian(x, th),
            r,
        )
        self.mean, self.cov = res.mean, res.cov
        self.mean_post, self.cov_post = res.mean, res.cov
        self.last_update = res
        return res

    def variance_of(self, block: str) -> np.ndarray:
        """Marginal variances of a named state block, e.g. ``"robot_position"``."""
        sl = self.model.layout[block]
        return np.diag(self.cov)[sl].copy()

    def snapshot(self) -> dict[str, Any]:
        """Current belief as plain arrays (for logs)."""
        return {"mean": self.mean.copy(), "cov": self.cov.copy()}


# ------------------------------------------------------------------------------------------
# compiled EKF step (the plant's follower: one call per operator step)
# ------------------------------------------------------------------------------------------
#
# BeliefEKF.update/predict cost ~300 us per operator step on this machine class, nearly all of
# it interpreter and numpy per-call overhead on 24 x 24 matrices: six CasADi evaluations through
# Python, ~30 small numpy operations, a LAPACK solve. The kernels below do the same arithmetic
# in compiled loops (numba) and evaluate the models' CasADi functions as generated C called
# from inside the kernel, so one operator step is two calls from Python. They agree with the
# numpy path to round-off (different summation orders, Cholesky instead of LU solves; tested
# to 1e-12 in tests/follower/test_follower_compiled_ekf.py). Exact zeros of the Jacobians
# (the delay registers' shift rows, unobserved states) are skipped: adding 0 * x changes no bit.

from teleonudge.models.jit import njit as _njit
from teleonudge.models.jit import numba as _numba

try:  # pragma: no cover - environment-dependent
    if _numba is None:
        raise ImportError("numba unavailable or disabled (TELEONUDGE_NO_JIT)")
    from llvmlite import ir as _ir
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _call_casadi(typingctx, fptr, arg, res, iw, w):  # type: ignore[no-untyped-def]
        """Call a CasADi-generated ``int f(const double** arg, double** res, casadi_int* iw,
        double* w, int mem)`` by address (all arguments int64 addresses)."""
        from numba import types

        sig = types.int32(types.int64, types.int64, types.int64, types.int64, types.int64)

        def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
            fp, a, r, i, ww = args
            p8 = _ir.IntType(8).as_pointer()
            fnty = _ir.FunctionType(_ir.IntType(32), [p8, p8, p8, p8, _ir.IntType(32)])
            f = builder.inttoptr(fp, fnty.as_pointer())
            return builder.call(f, [builder.inttoptr(a, p8), builder.inttoptr(r, p8), builder.inttoptr(i, p8),
                                    builder.inttoptr(ww, p8), _ir.Constant(_ir.IntType(32), 0)])

        return sig, codegen
except ImportError:  # pragma: no cover
    _numba = None

def step_block_offsets(nx: int, ny: int, nu: int) -> tuple[int, ...]:
    """Where :func:`compiled_step_block` writes its outputs in the block (its o1..o8 are the
    same sums, tested): the starts of the
    posterior mean (nx), posterior covariance (nx, nx), innovation (ny), S (ny, ny), K (nx, ny),
    command (nu), prior mean (nx), prior covariance (nx, nx), applied force (nu), and the size."""
    o = [0]
    for n in (nx, nx * nx, ny, ny * ny, nx * ny, nu, nx, nx * nx, nu):
        o.append(o[-1] + n)
    return tuple(o)


# the five functions, in this order (rows of CompiledModelFunctions.addresses)
_F_H, _F_C, _F_R, _F_STEP, _F_JAC = range(5)


class CompiledModelFunctions:
    """h, C = dh/dx, diag R (observation model) and f_d, A = df_d/dx (teleoperation model) as
    one C library (CasADi code generation; densified outputs, column-major), with the buffers
    their arguments point to: inputs x, u, theta, phi are shared by all five. Built with
    :meth:`create`; None when numba or a C compiler is unavailable (``TELEONUDGE_JIT=0``,
    ``TELEONUDGE_NO_JIT``). The library is cached on disk like :func:`~teleonudge.models.symbolic.compile_function`'s."""

    def __init__(self, lib: Any, names: list[str], model: TeleopModel, observation: ObservationModel, outs: list[int]) -> None:
        import ctypes

        self._lib = lib
        # every buffer is a region of one array (``buffers``; starts and end in ``buffer_offsets``:
        # x, u, theta, phi, then the five outputs), so a kernel takes two arguments, not nine
        sizes = [model.nx, model.nu, model.ntheta, observation.nphi, *outs]
        self.buffer_offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.buffers = np.zeros(int(self.buffer_offsets[-1]))
        views = [self.buffers[self.buffer_offsets[i]:self.buffer_offsets[i + 1]] for i in range(len(sizes))]
        self.x, self.u, self.theta, self.phi = views[:4]
        self.out = views[4:]
        inputs = {_F_H: (self.x, self.theta), _F_C: (self.x, self.theta), _F_R: (self.x, self.theta, self.phi),
                  _F_STEP: (self.x, self.u, self.theta), _F_JAC: (self.x, self.u, self.theta)}
        self._keep: list[np.ndarray] = []
        rows = []
        for k, name in enumerate(names):
            sz = [ctypes.c_longlong() for _ in range(4)]
            getattr(lib, f"{name}_work")(*[ctypes.byref(s) for s in sz])
            n_arg, n_res, n_iw, n_w = (max(int(s.value), 1) for s in sz)
            arg = np.zeros(max(n_arg, len(inputs[k])), dtype=np.int64)
            for i, buf in enumerate(inputs[k]):
                arg[i] = buf.ctypes.data
            res = np.zeros(n_res, dtype=np.int64)
            res[0] = self.out[k].ctypes.data
            iw = np.zeros(n_iw, dtype=np.int64)
            w = np.zeros(n_w)
            self._keep += [arg, res, iw, w]
            fn = ctypes.cast(getattr(lib, name), ctypes.c_void_p).value
            rows.append([fn, arg.ctypes.data, res.ctypes.data, iw.ctypes.data, w.ctypes.data])
        self.addresses = np.array(rows, dtype=np.int64)

    @classmethod
    def create(cls, model: TeleopModel, observation: ObservationModel) -> CompiledModelFunctions | None:
        if _numba is None:
            return None
        import ctypes
        import subprocess
        import warnings

        import casadi as ca

        from teleonudge.models.symbolic import compile_library

        fns = [observation.h, observation.h_jacobian, observation.r_diag, model.f_discrete, model.f_state_jacobian]
        names = ["tn_ekf_h", "tn_ekf_c", "tn_ekf_r", "tn_ekf_f", "tn_ekf_a"]
        dense, outs = [], []
        for f, name in zip(fns, names):
            ins = f.sx_in()
            o = ca.densify(f.call(ins)[0])
            dense.append(ca.Function(name, ins, [o]))
            outs.append(int(o.numel()))
        try:
            lib_path = compile_library(dense, "tn_ekf")  # as compile_function: no fast-math, the VM's operation order
            if lib_path is None:
                return None
            lib = ctypes.CDLL(str(lib_path))
        except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
            warnings.warn(f"could not compile the EKF's model functions ({exc}); using the numpy path", stacklevel=2)
            return None
        return cls(lib, names, model, observation, outs)


if _numba is not None:

    @_njit
    def _eval_fn(addr, k):  # pragma: no cover - compiled
        _call_casadi(addr[k, 0], addr[k, 1], addr[k, 2], addr[k, 3], addr[k, 4])

    # sparse products: C, I - K C and A have few nonzeros per row (observed states, shift
    # registers, axis blocks); each product visits only those, in the same order every time

    @_njit
    def _row_nonzeros(m):  # pragma: no cover - compiled
        """The nonzero columns of each row of ``m``: (columns (rows, cols), counts (rows,))."""
        nz = np.empty(m.shape, dtype=np.int64)
        nn = np.zeros(m.shape[0], dtype=np.int64)
        for i in range(m.shape[0]):
            for k in range(m.shape[1]):
                if m[i, k] != 0.0:
                    nz[i, nn[i]] = k
                    nn[i] += 1
        return nz, nn

    @_njit
    def _sparse_times(m, nz, nn, dense):  # pragma: no cover - compiled
        """m @ dense, visiting the nonzeros (nz, nn) of m's rows."""
        out = np.zeros((m.shape[0], dense.shape[1]))
        for i in range(m.shape[0]):
            for t in range(nn[i]):
                k = nz[i, t]
                v = m[i, k]
                for j in range(dense.shape[1]):
                    out[i, j] += v * dense[k, j]
        return out

    @_njit
    def _times_sparse_t_wide_t(left, m, nz, nn):  # pragma: no cover - compiled
        """(left @ m^T)^T (rows of m, rows of left), visiting the nonzeros (nz, nn) of m's rows,
        with the rows of ``left`` as the innermost loop: every entry is 0.0 + the same products
        added in the same order as a row-by-row product, but the entries' sums are independent,
        so the loop vectorises instead of waiting on one floating-point addition after another.
        Returned transposed: the callers read it symmetrised (or transposed) anyway."""
        n = left.shape[0]
        rows = m.shape[0]
        lt = np.empty((left.shape[1], n))
        for i in range(n):
            for k in range(left.shape[1]):
                lt[k, i] = left[i, k]
        out_t = np.zeros((rows, n))
        for j in range(rows):
            for t in range(nn[j]):
                k = nz[j, t]
                v = m[j, k]
                for i in range(n):
                    out_t[j, i] += lt[k, i] * v
        return out_t

    @_njit
    def _observed_columns(c_nz, c_nn, nx):  # pragma: no cover - compiled
        """The columns where some row of a sparse matrix (nonzeros c_nz, c_nn) is nonzero, ascending."""
        seen = np.zeros(nx, dtype=np.bool_)
        for i in range(c_nn.shape[0]):
            for t in range(c_nn[i]):
                seen[c_nz[i, t]] = True
        return np.nonzero(seen)[0]

    @_njit
    def _row_nonzeros_among(m, columns):  # pragma: no cover - compiled
        """:func:`_row_nonzeros` of a square ``m`` that is zero off its diagonal but in the
        ascending ``columns``: the same lists (ascending, exact zeros left out), without scanning
        the zeros."""
        n = m.shape[0]
        nz = np.empty(m.shape, dtype=np.int64)
        nn = np.zeros(n, dtype=np.int64)
        for a in range(n):
            cnt = 0
            diag_done = False
            for t in range(columns.shape[0]):
                b = columns[t]
                if not diag_done and a <= b:
                    if a < b and m[a, a] != 0.0:
                        nz[a, cnt] = a
                        cnt += 1
                    diag_done = True
                if m[a, b] != 0.0:
                    nz[a, cnt] = b
                    cnt += 1
            if not diag_done and m[a, a] != 0.0:
                nz[a, cnt] = a
                cnt += 1
            nn[a] = cnt
        return nz, nn

    @_njit
    def _times_sparse_t_into(left, m, nz, nn, out):  # pragma: no cover - compiled
        """out = left @ m^T, visiting the nonzeros (nz, nn) of m's rows."""
        for i in range(left.shape[0]):
            for j in range(m.shape[0]):
                acc = 0.0
                for t in range(nn[j]):
                    k = nz[j, t]
                    acc += left[i, k] * m[j, k]
                out[i, j] = acc

    @_njit
    def _symmetrised_into(p, out):  # pragma: no cover - compiled
        """out = (p + p^T) / 2."""
        n = p.shape[0]
        for i in range(n):
            for j in range(n):
                out[i, j] = 0.5 * (p[i, j] + p[j, i])

    @_njit
    def _update_command_into(addr, xb, ub, thb, phib, h_out, c_out, r_out, f_out, mean, cov, y, r_in, have_r, theta,
                                phi, x_ref, u_ref, gain_k, rp_lo, rp_hi, kappa, sigma_ref, scaling, max_force, forward_u,
                                forward_theta, gain_factor, y_noise, mean_post, cov_post, innov, s,
                               gain, u):  # pragma: no cover
        """:func:`compiled_update_command` into the caller's ``mean_post`` (nx,), ``cov_post``
        (nx, nx), ``innov`` (ny,), ``s`` (ny, ny), ``gain`` (nx, ny) and ``u`` (nu,); returns
        (status, nis, log_likelihood, alpha), the arrays valid only for status 0.

        :func:`ekf_update` (Joseph form) with R, h, C from the compiled functions at ``mean``,
        then FollowerOperator.command on the posterior — or, with a forward model, on the
        posterior mean predicted through the inputs ``forward_u`` (m, nu), oldest first, by the
        compiled f_d at ``forward_theta`` (m = 0: no prediction; a Smith predictor over a
        reaction delay passes its pending commands). alpha(Sigma) is the posterior's. With
        ``gain_factor`` g != 1 the clipped command u becomes clip(u_ref + g (u - u_ref)).
        Returns (status, mean_post, cov_post, innovation, S, K, nis, log_likelihood, u_cmd,
        alpha); status 1 = y not finite, 2 = S not positive definite (nothing else is valid
        then). Leaves theta (or forward_theta) in the theta buffer.

        ``y_noise`` (ny,) standard normal draws: the observation is ``y + sqrt(r) y_noise``
        (perception noise at the R used for the update: ``r_in`` or R at ``mean``); 0 entries:
        ``y`` itself. Status 1 then also covers an R that is not finite or negative (math.sqrt
        gives NaN): FollowerOperator evaluates R again in Python to name the rows."""
        nx = mean.shape[0]
        ny = y.shape[0]
        perceive = y_noise.shape[0] > 0
        if not perceive:
            for i in range(ny):
                if not np.isfinite(y[i]):
                    return 1, 0.0, 0.0, 1.0
        for i in range(nx):
            xb[i] = mean[i]
        for i in range(theta.shape[0]):
            thb[i] = theta[i]
        for i in range(phi.shape[0]):
            phib[i] = phi[i]
        if have_r:
            r = r_in.copy()
        else:
            _eval_fn(addr, 2)
            r = r_out.copy()
        yv = y
        if perceive:
            yv = np.empty(ny)
            for i in range(ny):
                yv[i] = y[i] + math.sqrt(r[i]) * y_noise[i]
            for i in range(ny):
                if not np.isfinite(yv[i]):
                    return 1, 0.0, 0.0, 1.0
        _eval_fn(addr, 0)
        _eval_fn(addr, 1)
        c = np.empty((ny, nx))
        for j in range(nx):
            for i in range(ny):
                c[i, j] = c_out[i + j * ny]
        for i in range(ny):
            innov[i] = yv[i] - h_out[i]
        c_nz, c_nn = _row_nonzeros(c)  # C is sparse: a few states are observed
        cp = _sparse_times(c, c_nz, c_nn, cov)  # C P
        _times_sparse_t_into(cp, c, c_nz, c_nn, s)  # C P C^T + R
        for i in range(ny):
            s[i, i] += r[i]
        chol = np.zeros((ny, ny))
        for j in range(ny):
            d = s[j, j]
            for k in range(j):
                d -= chol[j, k] * chol[j, k]
            if not d > 0.0:
                return 2, 0.0, 0.0, 1.0
            ljj = math.sqrt(d)
            chol[j, j] = ljj
            for i in range(j + 1, ny):
                v = s[i, j]
                for k in range(j):
                    v -= chol[i, k] * chol[j, k]
                chol[i, j] = v / ljj
        # W = S^-1 [C P | innovation] by the two triangular solves, all columns at once
        wmat = np.empty((ny, nx + 1))
        for i in range(ny):
            for j in range(nx):
                wmat[i, j] = cp[i, j]
            wmat[i, nx] = innov[i]
        # exact zeros of L (rows of S that C does not couple: unobserved cue rows) are skipped:
        # w - 0 * x is w for finite x, and no entry of W is -0.0 (its columns start as sums
        # from +0.0 or as the innovation, and w - v is -0.0 only for w = -0.0), so the same bits
        for i in range(ny):
            for k in range(i):
                lik = chol[i, k]
                if lik == 0.0:
                    continue
                for col in range(nx + 1):
                    wmat[i, col] -= lik * wmat[k, col]
            lii = chol[i, i]
            for col in range(nx + 1):
                wmat[i, col] = wmat[i, col] / lii
        for i in range(ny - 1, -1, -1):
            for k in range(i + 1, ny):
                lki = chol[k, i]
                if lki == 0.0:
                    continue
                for col in range(nx + 1):
                    wmat[i, col] -= lki * wmat[k, col]
            lii = chol[i, i]
            for col in range(nx + 1):
                wmat[i, col] = wmat[i, col] / lii
        for i in range(ny):
            for j in range(nx):
                gain[j, i] = wmat[i, j]
        ikc = np.zeros((nx, nx))  # I - K C (identity but for the observed columns)
        for a in range(nx):
            for i in range(ny):
                g = gain[a, i]
                for t in range(c_nn[i]):
                    b = c_nz[i, t]
                    ikc[a, b] -= g * c[i, b]
            ikc[a, a] += 1.0
        k_nz, k_nn = _row_nonzeros_among(ikc, _observed_columns(c_nz, c_nn, nx))
        # Joseph form: (I - K C) P (I - K C)^T + K R K^T, kept transposed (post_t[j, i] = post[i, j])
        post_t = _times_sparse_t_wide_t(_sparse_times(ikc, k_nz, k_nn, cov), ikc, k_nz, k_nn)
        gr = np.empty((nx, ny))  # K R
        for a in range(nx):
            for i in range(ny):
                gr[a, i] = gain[a, i] * r[i]
        # K R K^T: entry (a, b) is 0.0 + sum_i gr[a, i] K[b, i] in i order; b innermost (K^T's
        # rows are wmat's first nx columns) so the sums run side by side: the same bits
        # (an exact zero of K R adds 0 * w = +-0 to a sum that started at +0.0: skipped, the same bits)
        acc_row = np.empty(nx)
        for a in range(nx):
            for b in range(nx):
                acc_row[b] = 0.0
            for i in range(ny):
                g = gr[a, i]
                if g == 0.0:
                    continue
                for b in range(nx):
                    acc_row[b] += g * wmat[i, b]
            for b in range(nx):
                post_t[b, a] = post_t[b, a] + acc_row[b]
        _symmetrised_into(post_t, cov_post)  # 0.5 (post[i, j] + post[j, i]): addition commutes bit for bit
        for a in range(nx):
            acc_row[a] = 0.0
        for i in range(ny):
            inn = innov[i]
            for a in range(nx):
                acc_row[a] += wmat[i, a] * inn
        for a in range(nx):
            mean_post[a] = mean[a] + acc_row[a]
        nis = 0.0
        logdet = 0.0
        for i in range(ny):
            nis += innov[i] * wmat[i, nx]
            logdet += math.log(chol[i, i])
        loglik = -0.5 * (nis + 2.0 * logdet + ny * _LOG_2PI)
        # the mean the command acts on: the posterior, or its prediction through forward_u
        x_cmd = mean_post
        if forward_u.shape[0] > 0:
            for i in range(forward_theta.shape[0]):
                thb[i] = forward_theta[i]
            for step in range(forward_u.shape[0]):
                for i in range(nx):
                    xb[i] = x_cmd[i]
                for i in range(forward_u.shape[1]):
                    ub[i] = forward_u[step, i]
                _eval_fn(addr, 3)
                x_cmd = f_out[:nx].copy()
        # command: u_ref - alpha K (mu - x_ref), clipped (eq. 4.12; lqg.UncertaintyScaling)
        alpha = 1.0
        if scaling:
            var = 0.0
            for i in range(rp_lo, rp_hi):
                var += cov_post[i, i]
            var = var / (rp_hi - rp_lo)
            alpha = 1.0 / (1.0 + kappa * max(var, 0.0) / sigma_ref**2)
        nu = u_ref.shape[0]
        for i in range(nu):
            acc = 0.0
            for j in range(nx):
                acc += gain_k[i, j] * (x_cmd[j] - x_ref[j])
            u[i] = min(max(u_ref[i] - alpha * acc, -max_force), max_force)
        if gain_factor != 1.0:  # the feedback part scaled (a heeded speed warning), clipped again
            for i in range(nu):
                u[i] = min(max(u_ref[i] + gain_factor * (u[i] - u_ref[i]), -max_force), max_force)
        return 0, nis, loglik, alpha

    @_njit
    def compiled_update_command(addr, xb, ub, thb, phib, h_out, c_out, r_out, f_out, mean, cov, y, r_in, have_r, theta,
                                phi, x_ref, u_ref, gain_k, rp_lo, rp_hi, kappa, sigma_ref, scaling, max_force, forward_u,
                                forward_theta, gain_factor, y_noise):  # pragma: no cover
        """:func:`_update_command_into` into fresh arrays: returns (status, mean_post, cov_post,
        innovation, S, K, nis, log_likelihood, u_cmd, alpha); status 1 = y not finite, 2 = S not
        positive definite (nothing else is valid then)."""
        nx = mean.shape[0]
        ny = y.shape[0]
        nu = u_ref.shape[0]
        mean_post, cov_post, innov = np.empty(nx), np.empty((nx, nx)), np.empty(ny)
        s, gain, u = np.empty((ny, ny)), np.empty((nx, ny)), np.empty(nu)
        status, nis, loglik, alpha = _update_command_into(
            addr, xb, ub, thb, phib, h_out, c_out, r_out, f_out, mean, cov, y, r_in, have_r, theta, phi, x_ref, u_ref,
            gain_k, rp_lo, rp_hi, kappa, sigma_ref, scaling, max_force, forward_u, forward_theta, gain_factor, y_noise,
            mean_post, cov_post, innov, s, gain, u)
        if status != 0:
            return status, mean, cov, y, cov, cov, 0.0, 0.0, u_ref, 1.0
        return 0, mean_post, cov_post, innov, s, gain, nis, loglik, u, alpha

    @_njit
    def _predict_into(addr, xb, ub, thb, f_out, a_out, mean, cov, u, theta, q, noise, noise_std, noise_fraction, mean_prior,
                      cov_prior, applied):  # pragma: no cover
        """:func:`compiled_predict` into the caller's ``mean_prior`` (nx,), ``cov_prior`` (nx, nx)
        and ``applied`` (nu,) = u + (noise_std + noise_fraction |u|) noise."""
        nx = mean.shape[0]
        for i in range(nx):
            xb[i] = mean[i]
        for i in range(u.shape[0]):
            ub[i] = u[i]
        for i in range(theta.shape[0]):
            thb[i] = theta[i]
        _eval_fn(addr, 4)
        _eval_fn(addr, 3)
        a = np.empty((nx, nx))
        for j in range(nx):
            for i in range(nx):
                a[i, j] = a_out[i + j * nx]
        a_nz, a_nn = _row_nonzeros(a)  # shift registers, axis blocks
        p_t = _times_sparse_t_wide_t(_sparse_times(a, a_nz, a_nn, cov), a, a_nz, a_nn)  # (A P A^T)^T
        for j in range(nx):
            for i in range(nx):
                p_t[j, i] = p_t[j, i] + q[i, j]  # + Q: p[i, j] + q[i, j]
        _symmetrised_into(p_t, cov_prior)
        for i in range(nx):
            mean_prior[i] = f_out[i]
        for i in range(u.shape[0]):
            applied[i] = u[i] + (noise_std + noise_fraction * abs(u[i])) * noise[i]

    @_njit
    def compiled_predict(addr, xb, ub, thb, f_out, a_out, mean, cov, u, theta, q, noise, noise_std, noise_fraction):  # pragma: no cover
        """:func:`ekf_predict` with f_d and A from the compiled functions at (mean, u, theta),
        and the motor noise of FollowerOperator.act: returns (mean_prior, cov_prior,
        u + (noise_std + noise_fraction |u|) noise)."""
        nx = mean.shape[0]
        mean_prior, cov_prior, applied = np.empty(nx), np.empty((nx, nx)), np.empty(u.shape[0])
        _predict_into(addr, xb, ub, thb, f_out, a_out, mean, cov, u, theta, q, noise, noise_std, noise_fraction, mean_prior,
                      cov_prior, applied)
        return mean_prior, cov_prior, applied

    @_njit
    def compiled_step_block(addr, xb, ub, thb, phib, h_out, c_out, r_out, f_out, a_out, mean, cov, y, r_in, have_r, theta,
                            phi, x_ref, u_ref, gain_k, rp_lo, rp_hi, kappa, sigma_ref, scaling, max_force, forward_u,
                            forward_theta, gain_factor, y_noise, q, noise, noise_std, noise_fraction,
                            block):  # pragma: no cover - compiled
        """:func:`compiled_step_into` with its nine outputs as consecutive regions of one fresh
        ``block`` at :func:`step_block_offsets` (the offsets o1..o8 below are the same sums;
        tests/follower/test_follower_compiled_ekf.py holds them together): one allocation in the
        Python caller instead of nine, and the posterior and diagnostics need no array objects
        until they are read. Called through :func:`compiled_step_packed`, the entry point
        FollowerOperator uses."""
        nx = mean.shape[0]
        ny = y.shape[0]
        nu = u_ref.shape[0]
        o1 = nx
        o2 = o1 + nx * nx
        o3 = o2 + ny
        o4 = o3 + ny * ny
        o5 = o4 + nx * ny
        o6 = o5 + nu
        o7 = o6 + nx
        o8 = o7 + nx * nx
        return compiled_step_into(addr, xb, ub, thb, phib, h_out, c_out, r_out, f_out, a_out, mean, cov, y, r_in, have_r,
                                  theta, phi, x_ref, u_ref, gain_k, rp_lo, rp_hi, kappa, sigma_ref, scaling, max_force,
                                  forward_u, forward_theta, gain_factor, y_noise, q, noise, noise_std, noise_fraction,
                                  block[0:o1], block[o1:o2].reshape((nx, nx)), block[o2:o3], block[o3:o4].reshape((ny, ny)),
                                  block[o4:o5].reshape((nx, ny)), block[o5:o6], block[o6:o7], block[o7:o8].reshape((nx, nx)),
                                  block[o8:o8 + nu])

    @_njit
    def compiled_step_packed(addr, buffers, offsets, mean, cov, y, r_in, have_r, theta, phi, x_ref, u_ref, gain_k, law, forward_u,
                             forward_theta, gain_factor, y_noise, q, noise, block):  # pragma: no cover - compiled
        """:func:`compiled_step_block` with the functions' buffers as the regions of
        ``buffers`` (:attr:`CompiledModelFunctions.buffer_offsets`) and the law's constants packed
        in ``law`` = (rp_lo, rp_hi, kappa, sigma_ref, scaling (1/0), max_force, noise_std,
        noise_fraction): 21 arguments instead of 35 (each costs the call its unboxing)."""
        o = offsets
        return compiled_step_block(addr, buffers[o[0]:o[1]], buffers[o[1]:o[2]], buffers[o[2]:o[3]], buffers[o[3]:o[4]],
                                   buffers[o[4]:o[5]], buffers[o[5]:o[6]], buffers[o[6]:o[7]], buffers[o[7]:o[8]],
                                   buffers[o[8]:o[9]], mean, cov, y, r_in, have_r, theta, phi, x_ref, u_ref, gain_k,
                                   int(law[0]), int(law[1]), law[2], law[3], law[4] != 0.0, law[5], forward_u, forward_theta,
                                   gain_factor, y_noise, q, noise, law[6], law[7], block)

    @_njit
    def compiled_step_into(addr, xb, ub, thb, phib, h_out, c_out, r_out, f_out, a_out, mean, cov, y, r_in, have_r, theta,
                           phi, x_ref, u_ref, gain_k, rp_lo, rp_hi, kappa, sigma_ref, scaling, max_force, forward_u,
                           forward_theta, gain_factor, y_noise, q, noise, noise_std, noise_fraction, mean_post, cov_post,
                           innov, s, gain, u_cmd, mean_prior, cov_prior, applied):  # pragma: no cover - compiled
        """:func:`compiled_update_command` then :func:`compiled_predict` with the command itself
        (no reaction delay), in one call, writing the nine arrays (posterior mean and covariance,
        innovation, S, K, the command, prior mean and covariance, the applied force) into
        ``mean_post`` ... ``applied`` (valid only when status is 0), which
        :func:`compiled_step_block` passes as regions of its block (boxing arrays allocated inside
        a kernel costs ~1 us each on return, more than the copies). The body of
        :func:`compiled_step_packed` (via :func:`compiled_step_block`), not called from Python
        itself. Returns (status, nis, log_likelihood, alpha)."""
        status, nis, loglik, alpha = _update_command_into(
            addr, xb, ub, thb, phib, h_out, c_out, r_out, f_out, mean, cov, y, r_in, have_r, theta, phi, x_ref, u_ref,
            gain_k, rp_lo, rp_hi, kappa, sigma_ref, scaling, max_force, forward_u, forward_theta, gain_factor, y_noise,
            mean_post, cov_post, innov, s, gain, u_cmd)
        if status != 0:
            return status, nis, loglik, alpha
        _predict_into(addr, xb, ub, thb, f_out, a_out, mean_post, cov_post, u_cmd, theta, q, noise, noise_std, noise_fraction,
                      mean_prior, cov_prior, applied)
        return status, nis, loglik, alpha
