"""Batches of evaluations of a model's CasADi Functions as compiled C loops.

:class:`BatchFunction` evaluates a CasADi Function (dense column-vector inputs and outputs) for
B argument rows at once: CasADi's own code generator writes the C of the Function (the same
expression graph the model evaluates one state at a time), a small wrapper loops over the
batch, and the shared library is compiled once (``cc -O2`` with speed-only flags, no fast-math,
so the results equal CasADi's own evaluation to the last bit, which tests check) and kept in the
cache directory under the hash of its source. Without a C compiler it falls back to evaluating
the Function's ``map`` (slower, same numbers).

:class:`BatchStep` is ``f_discrete(x, u, theta)`` of a
:class:`~teleonudge.models.teleop.TeleopModel`; :class:`BatchOutputs` its ``f_outputs(x,
theta)`` (robot command, rendered force, contact force, contact potential, holding force).

:class:`FusedTrials` is the batched engine's whole per-trial step (:mod:`teleonudge.studies.batch`)
as one C function over the rows of a batch, with the model's and the observation's generated C
in the same library: one call steps every trial until it next needs Python, so the per-step
cost is arithmetic, not call overhead (a ctypes call costs ~25 us; a trial step ~10 us of C).
"""

from __future__ import annotations

import ctypes
import subprocess
import warnings

import numpy as np

from teleonudge.models.symbolic import EXACT_SPEED_FLAGS, compile_library

__all__ = ["BatchFunction", "BatchStep", "BatchOutputs", "BatchObservation", "FusedTrials"]

_LIBS: dict[str, ctypes.CDLL] = {}

#: Compiler flags of the batch libraries and the fused loop: -O2 and the speed-only flags
#: (:data:`~teleonudge.models.symbolic.EXACT_SPEED_FLAGS`: CasADi's helpers inlined, repeated math
#: calls of one argument evaluated once; f_discrete 2.4 -> 1.3 us per call, the same bits).
_CFLAGS = ("-O2", *EXACT_SPEED_FLAGS, "-shared", "-fPIC")


def _wrapper(name: str, n_in: int, n_out: int) -> str:
    ins = ", ".join(f"const double* in{i}, int s{i}" for i in range(n_in))
    outs = ", ".join(f"double* out{i}, int r{i}" for i in range(n_out))
    set_in = " ".join(f"arg[{i}] = in{i} + (long)b * s{i};" for i in range(n_in))
    set_out = " ".join(f"res[{i}] = out{i} + (long)b * r{i};" for i in range(n_out))
    return (
        "#include <stdlib.h>\n"
        f'#include "{name}.h"\n'
        f"int {name}_batch(int B, {ins}, {outs}) {{\n"
        "  casadi_int sz_arg, sz_res, sz_iw, sz_w;\n"
        f"  {name}_work(&sz_arg, &sz_res, &sz_iw, &sz_w);\n"
        "  const double* arg[64]; double* res[64];\n"
        "  casadi_int* iw = (casadi_int*)malloc(sizeof(casadi_int) * (sz_iw + 1));\n"
        "  double* w = (double*)malloc(sizeof(double) * (sz_w + 1));\n"
        "  for (int b = 0; b < B; ++b) {\n"
        f"    {set_in} {set_out}\n"
        f"    {name}(arg, res, iw, w, 0);\n"
        "  }\n"
        "  free(iw); free(w);\n"
        "  return 0;\n"
        "}\n"
    )


def _build(function) -> ctypes.CDLL | None:
    """The Function's generated C plus the batch loop (:func:`_wrapper`) as one shared library,
    compiled once per machine (:func:`~teleonudge.models.symbolic.compile_library`); None without
    a compiler or when compilation fails (the caller falls back to the Function's ``map``)."""
    name = function.name()
    wrapper = _wrapper(name, function.n_in(), function.n_out())
    try:
        lib_path = compile_library([function], name, header=True, extra_sources={"wrap.c": wrapper},
                                   flags=_CFLAGS)
    except (OSError, RuntimeError, subprocess.SubprocessError):
        return None
    if lib_path is None:
        return None
    lib = _LIBS.get(str(lib_path))
    if lib is None:
        lib = _LIBS[str(lib_path)] = ctypes.CDLL(str(lib_path))
    return lib


class BatchFunction:
    """A CasADi Function over a batch: ``f(*inputs)`` with inputs (B, n_i) (or (n_i,) shared)
    returns a tuple of outputs (B, m_j)."""

    def __init__(self, function, compiled: bool = True) -> None:
        self.function = function
        self.in_sizes = [function.size1_in(i) * function.size2_in(i) for i in range(function.n_in())]
        self.out_sizes = [function.size1_out(i) * function.size2_out(i) for i in range(function.n_out())]
        self._fn = None
        if compiled:
            lib = _build(function)
            if lib is not None:
                fn = getattr(lib, f"{function.name()}_batch")
                # raw addresses (c_void_p from ints): converting each array through
                # ndarray.ctypes.data_as cost more than the C loop for small batches
                fn.argtypes = [ctypes.c_int] + [ctypes.c_void_p, ctypes.c_int] * (len(self.in_sizes) + len(self.out_sizes))
                fn.restype = ctypes.c_int
                self._fn = fn
        self.compiled = self._fn is not None

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        args = []
        rows = []
        for a, n in zip(inputs, self.in_sizes):
            a = np.ascontiguousarray(a, dtype=np.float64)
            if a.ndim == 1:
                args.append((a, 0))  # shared by every row (stride 0)
            else:
                args.append((a, n))
                rows.append(a.shape[0])
        b = max(rows) if rows else 1
        outs = [np.empty((b, m)) for m in self.out_sizes]
        if self._fn is None:
            fm = self.function.map(b)
            res = fm(*[a if s == 0 else a.T for a, s in args])
            res = res if isinstance(res, (list, tuple)) else [res]
            return tuple(np.asarray(r).reshape(m, b).T.copy() for r, m in zip(res, self.out_sizes))
        call: list = [b]
        for a, s in args:
            call += [a.ctypes.data, s]  # the arrays stay referenced in args/outs during the call
        for o, m in zip(outs, self.out_sizes):
            call += [o.ctypes.data, m]
        self._fn(*call)
        return tuple(outs)


class BatchStep(BatchFunction):
    """``f_discrete(x, u, theta)`` of a TeleopModel over a batch -> (B, nx)."""

    def __init__(self, model, compiled: bool = True) -> None:
        super().__init__(model.f_discrete, compiled)
        self.model = model

    def __call__(self, x: np.ndarray, u: np.ndarray, theta: np.ndarray) -> np.ndarray:  # type: ignore[override]
        return super().__call__(x, u, theta)[0]


class BatchOutputs(BatchFunction):
    """``f_outputs(x, theta)`` of a TeleopModel over a batch: (robot_command, rendered_force,
    contact_force, contact_potential, holding_force), each (B, .)."""

    def __init__(self, model, compiled: bool = True) -> None:
        super().__init__(model.f_outputs, compiled)
        self.model = model


class BatchObservation:
    """The observation model's ``h(x, theta)`` and ``diag R(x, theta, phi)`` over a batch, as
    compiled C loops (-> (B, ny) each)."""

    def __init__(self, observation, compiled: bool = True) -> None:
        self.observation = observation
        self._h = BatchFunction(observation.h, compiled)
        self._r = BatchFunction(observation.r_diag, compiled)
        self.compiled = self._h.compiled and self._r.compiled

    def observe(self, x: np.ndarray, theta: np.ndarray) -> np.ndarray:
        return self._h(x, theta)[0]

    def noise_var(self, x: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        return self._r(x, theta, phi)[0]


# -- the fused per-trial loop of the batched engine ------------------------------------------------------
#: Slots of the pointer table handed to the fused kernel (:class:`FusedTrials`), in order.
FUSED_ARRAYS = (
    "X", "MU", "U", "PEND", "DELAY", "TH_INT", "TH_OBS", "TH_DYN", "PHI", "XREF", "UREF", "KP",
    "KB", "PS", "ALPHA", "STD", "BSTD", "DCUE", "SLOW", "SCALE", "SIG0", "SIG1", "UMAX", "KEY", "CTR", "FAC",
    "REF", "TOL", "PROG", "SUCC", "LIMIT", "GRASP", "ASSIST", "KS", "NEXT", "STATUS", "NROW", "ROWT", "ARM", "HAP",
    "PAR",
)
#: Scalars of the ``PAR`` array (float64), in order.
FUSED_PARAMS = (
    "dt", "decimation", "success_hold", "slowdown", "distance_smoothing", "distance_var", "edge0", "edge1", "edge2",
    "stall_time", "insertion", "mouth0", "mouth1", "mouth2", "p_bh0", "p_bh1", "p_bh2", "tool0", "tool1", "tool2",
    "insertion_depth", "insertion_lateral", "shift0", "shift1", "shift2", "lever_arm", "row_capacity", "pend_depth",
)
#: Status codes the kernel leaves per row. ``STATUS_ROWS_FULL``: the row's sensor-row buffers
#: (``row_capacity`` rows) are full at a step that logs a row; nothing of that step has run, so the
#: caller writes the buffered rows out (``NROW = 0``) and calls ``advance`` again for the row.
STATUS_BOUNDARY, STATUS_EVENT, STATUS_FINISHED, STATUS_NONFINITE, STATUS_ROWS_FULL = 1, 2, 3, 4, 5

_KERNEL = r"""
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include "@STEM@.h"

/* One trial of the batched engine stepped until Python is needed (see studies/batch.py):
   sensor rows, the finish test, the numeric step (observation, steady-state belief correction,
   distance cue, Smith predictor over the reaction delay, phase LQG, delay FIFO, motor and process
   noise, world step) and the task-event test. Rows are independent: a row's numbers do not depend
   on the other rows of the call. */

enum { @ENUM@, NPTR };
enum { @PENUM@, NPAR };
#define NB 4

typedef struct { const casadi_real* arg[64]; casadi_real* res[64]; casadi_int* iw; casadi_real* w; } ws_t;

static inline uint64_t smix(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
  return z ^ (z >> 31);
}

/* counter_normals of studies/batch.py for one row */
static void normals(uint64_t key, uint64_t ctr, double* z) {
  enum { HALF = (NZ + 1) / 2 };
  double u[2 * HALF];
  for (int l = 0; l < 2 * HALF; ++l) {
    uint64_t b = smix(key + 0x9E3779B97F4A7C15ULL * (ctr * (uint64_t)(2 * HALF) + (uint64_t)l + 1ULL));
    u[l] = ((double)(b >> 11) + 0.5) * (1.0 / 9007199254740992.0);
  }
  for (int l = 0; l < HALF; ++l) {
    double r = sqrt(-2.0 * log(u[l]));
    double a = 6.283185307179586 * u[HALF + l];
    if (l < NZ) z[l] = r * cos(a);
    if (HALF + l < NZ) z[HALF + l] = r * sin(a);
  }
}

static inline double clip(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

static void f_step(ws_t* s, const double* x, const double* u, const double* th, double* out) {
  s->arg[0] = x; s->arg[1] = u; s->arg[2] = th; s->res[0] = out;
  @F_STEP@(s->arg, s->res, s->iw, s->w, 0);
}
static void f_h(ws_t* s, const double* x, const double* th, double* out) {
  s->arg[0] = x; s->arg[1] = th; s->res[0] = out;
  @F_H@(s->arg, s->res, s->iw, s->w, 0);
}
static void f_r(ws_t* s, const double* x, const double* th, const double* phi, double* out) {
  s->arg[0] = x; s->arg[1] = th; s->arg[2] = phi; s->res[0] = out;
  @F_R@(s->arg, s->res, s->iw, s->w, 0);
}
static void f_out(ws_t* s, const double* x, const double* th, double* cmd, double* rend, double* cf, double* pot, double* hold) {
  s->arg[0] = x; s->arg[1] = th; s->res[0] = cmd; s->res[1] = rend; s->res[2] = cf; s->res[3] = pot; s->res[4] = hold;
  @F_OUT@(s->arg, s->res, s->iw, s->w, 0);
}

#define D(name) ((double*)P[name])
#define I(name) ((int64_t*)P[name])

static void write_row(ws_t* s, void** P, int64_t r, double tl) {
  const double* par = D(PAR);
  int64_t cap = (int64_t)par[Q_row_capacity];
  int64_t nr = I(NROW)[r]++;
  const double* x = D(X) + r * NX;
  double cmd[3], rend[3], cf[3], pot[1], hold[3];
  f_out(s, x, D(TH_DYN) + r * NTH, cmd, rend, cf, pot, hold);
  D(ROWT)[r * cap + nr] = tl;
  double* arm = D(ARM) + (r * cap + nr) * ARM_W;
  double* hap = D(HAP) + (r * cap + nr) * HAP_W;
  const double sh[3] = {par[Q_shift0], par[Q_shift1], par[Q_shift2]};
  for (int k = 0; k < 3; ++k) {
    arm[30 + k] = x[RP + k] + sh[k];
    arm[37 + k] = x[RV + k];
    arm[43 + k] = cf[k];
    arm[49 + k] = cmd[k] + sh[k];
    hap[2 + k] = x[HP + k];
    hap[9 + k] = x[HV + k];
    hap[15 + k] = rend[k];
  }
  arm[46] = -par[Q_lever_arm] * cf[1];
  arm[47] = par[Q_lever_arm] * cf[0];
  arm[57] = D(GRASP)[r];
  for (int k = 0; k < 4; ++k) hap[47 + k] = D(ASSIST)[r * 4 + k];
}

/* the numeric step of one row at trial time tl; 0 when the new state is finite */
static int numeric_step(ws_t* s, void** P, int64_t r, double tl) {
  const double* par = D(PAR);
  double z[NZ];
  normals(((uint64_t*)P[KEY])[r], ((uint64_t*)P[CTR])[r], z);
  ((uint64_t*)P[CTR])[r] += 1;
  const double *zy = z, *zu = z + NY, *zw = z + NY + NU;
  double* x = D(X) + r * NX;
  double* mu = D(MU) + r * NX;
  const double* thi = D(TH_INT) + r * NTH;
  const double* tho = D(TH_OBS) + r * NTH;
  const double* thd = D(TH_DYN) + r * NTH;
  double y[NY], rv[NY], hm[NY], inno[NY];
  f_h(s, x, tho, y);
  f_r(s, x, tho, D(PHI) + r * NPHI, rv);
  double scale = D(SCALE)[r];
  for (int j = 0; j < NY; ++j) y[j] += scale * sqrt(rv[j]) * zy[j];
  f_h(s, mu, thi, hm);
  for (int j = 0; j < NY; ++j) inno[j] = y[j] - hm[j];
  const double* rel = hm + VIS;
  double nrm = sqrt(rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2]);
  int band = 0;
  if (par[Q_edge0] < nrm) band = 1;
  if (par[Q_edge1] < nrm) band = 2;
  if (par[Q_edge2] < nrm) band = 3;
  const double* kg = D(KB) + (r * NB + band) * NX * NY;
  double post[NX];
  for (int i = 0; i < NX; ++i) {
    double acc = 0.0;
    for (int j = 0; j < NY; ++j) acc += inno[j] * kg[i * NY + j];
    post[i] = mu[i] + acc;
  }
  double alpha = D(ALPHA)[r * NB + band];
  D(BSTD)[r] = D(STD)[r * NB + band];
  if (I(DCUE)[r]) { /* the distance cue: a scalar update along the line of sight */
    const int si[3] = {SI0, SI1, SI2};
    const double* ps = D(PS) + (r * NB + band) * 3 * NX;
    double r1[3], c[3];
    for (int k = 0; k < 3; ++k) r1[k] = rel[k] + (post[si[k]] - mu[si[k]]);
    double eps = par[Q_distance_smoothing];
    double d1 = sqrt(r1[0] * r1[0] + r1[1] * r1[1] + r1[2] * r1[2] + eps * eps);
    for (int k = 0; k < 3; ++k) c[k] = r1[k] / d1;
    double sd = 0.0;
    for (int k = 0; k < 3; ++k)
      for (int l = 0; l < 3; ++l) sd += c[k] * ps[k * NX + si[l]] * c[l];
    sd += par[Q_distance_var];
    double g = (y[DROW] - d1) / sd;
    for (int i = 0; i < NX; ++i) {
      double pc = c[0] * ps[i] + c[1] * ps[NX + i] + c[2] * ps[2 * NX + i];
      post[i] += pc * g;
    }
  }
  /* the Smith predictor: the belief predicted over the reaction delay through the internal model */
  int64_t delay = I(DELAY)[r];
  const int64_t PD = (int64_t)par[Q_pend_depth];
  double* pend = D(PEND) + r * PD * NU;
  double xh[NX], tmp[NX], mu_next[NX];
  for (int i = 0; i < NX; ++i) xh[i] = post[i];
  for (int64_t j = 0; j < delay; ++j) {
    f_step(s, xh, pend + j * NU, thi, tmp);
    /* the first predictor step is f_step(post, pend[0], thi): with a delay, pend[0] is the input
       executed now (uexec below), so this is also the belief's own step — computed once */
    if (j == 0)
      for (int i = 0; i < NX; ++i) mu_next[i] = tmp[i];
    for (int i = 0; i < NX; ++i) xh[i] = tmp[i];
  }
  const double* kp = D(KP) + r * NU * NX;
  const double* xref = D(XREF) + r * NX;
  const double* uref = D(UREF) + r * NU;
  double umax = D(UMAX)[r], u[NU], uexec[NU], applied[NU];
  int slowed = tl < D(SLOW)[r];
  for (int a = 0; a < NU; ++a) {
    double fb = 0.0;
    for (int i = 0; i < NX; ++i) fb += kp[a * NX + i] * (xh[i] - xref[i]);
    u[a] = clip(uref[a] - alpha * fb, -umax, umax);
    if (slowed) u[a] = clip(uref[a] + par[Q_slowdown] * (u[a] - uref[a]), -umax, umax);
  }
  if (delay > 0) {
    for (int a = 0; a < NU; ++a) uexec[a] = pend[a];
    for (int64_t j = 0; j + 1 < PD; ++j)
      for (int a = 0; a < NU; ++a) pend[j * NU + a] = pend[(j + 1) * NU + a];
    for (int a = 0; a < NU; ++a) pend[(delay - 1) * NU + a] = u[a];
  } else {
    for (int a = 0; a < NU; ++a) uexec[a] = u[a];
  }
  double sig0 = D(SIG0)[r], sig1 = D(SIG1)[r];
  for (int a = 0; a < NU; ++a) applied[a] = uexec[a] + (sig0 + sig1 * fabs(uexec[a])) * zu[a];
  if (delay <= 0) f_step(s, post, uexec, thi, mu_next); /* with a delay: the first predictor step */
  for (int i = 0; i < NX; ++i) mu[i] = mu_next[i];
  double xn[NX];
  f_step(s, x, applied, thd, xn);
  const double* fac = D(FAC) + r * NX * NW;
  int finite = 1;
  for (int i = 0; i < NX; ++i) {
    double acc = 0.0;
    for (int j = 0; j < NW; ++j) acc += zw[j] * fac[i * NW + j];
    xn[i] += acc;
    if (!isfinite(xn[i])) finite = 0;
  }
  if (!finite) return 1;
  for (int i = 0; i < NX; ++i) x[i] = xn[i];
  for (int a = 0; a < NU; ++a) D(U)[r * NU + a] = applied[a];
  return 0;
}

/* phase progress due, insertion complete, or a stall: the trial's Python logic is needed */
static int event_due(void** P, int64_t r, double t) {
  const double* par = D(PAR);
  const double* pos = D(X) + r * NX + RP;
  const double* ref = D(REF) + r * 3;
  double dx = pos[0] - ref[0], dy = pos[1] - ref[1], dz = pos[2] - ref[2];
  if (sqrt(dx * dx + dy * dy + dz * dz) <= D(TOL)[r]) return 1;
  if (par[Q_insertion] != 0.0 && !isfinite(D(SUCC)[r])) {
    double tip0 = pos[0] - par[Q_p_bh0] + par[Q_tool0], tip1 = pos[1] - par[Q_p_bh1] + par[Q_tool1];
    double tip2 = pos[2] - par[Q_p_bh2] + par[Q_tool2];
    if (par[Q_mouth2] - tip2 >= par[Q_insertion_depth] && hypot(tip0 - par[Q_mouth0], tip1 - par[Q_mouth1]) <= par[Q_insertion_lateral])
      return 1;
  }
  return t - D(PROG)[r] >= par[Q_stall_time];
}

static int run_row(ws_t* s, void** P, int64_t r) {
  const double* par = D(PAR);
  const double dt = par[Q_dt];
  const int64_t dec = (int64_t)par[Q_decimation];
  for (;;) {
    int64_t ks = I(KS)[r];
    double tl = (double)ks * dt;
    if (ks % dec == 0) {
      /* never past the buffers' end, whatever the caller's flush rule: stop before this step */
      if (I(NROW)[r] >= (int64_t)par[Q_row_capacity]) return @ROWS_FULL@;
      write_row(s, P, r, tl);
    }
    double succ = D(SUCC)[r];
    if ((isfinite(succ) && tl >= succ + par[Q_success_hold] - 1e-9) || ks >= I(LIMIT)[r]) return @FINISHED@;
    if (numeric_step(s, P, r, tl)) return @NONFINITE@;
    I(KS)[r] = ks + 1;
    if (event_due(P, r, (double)(ks + 1) * dt)) return @EVENT@;
    if (ks + 1 >= I(NEXT)[r]) return @BOUNDARY@;
  }
}

int @STEM@_advance(int n, const int64_t* rows, void** P) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w, iw_max = 1, w_max = 1;
  @WORK@
  ws_t s;
  s.iw = (casadi_int*)malloc(sizeof(casadi_int) * iw_max);
  s.w = (casadi_real*)malloc(sizeof(casadi_real) * w_max);
  if (!s.iw || !s.w) { free(s.iw); free(s.w); return -1; }
  for (int q = 0; q < n; ++q) I(STATUS)[rows[q]] = run_row(&s, P, rows[q]);
  free(s.iw); free(s.w);
  return 0;
}
"""


class FusedTrials:
    """The batched engine's per-trial loop as one compiled C function (``advance``): each listed
    row (a trial) steps — sensor row, finish test, numeric step, task-event test — until it
    finishes, has a task event, or reaches its ``NEXT`` step (where the per-trial Python runs),
    and leaves a ``STATUS`` code. The model's ``f_discrete`` and ``f_outputs`` and the
    observation's ``h`` and ``r_diag`` are CasADi's generated C in the same library. The arrays are
    named by :data:`FUSED_ARRAYS` (C-contiguous, one row per slot; int64 / uint64 for counters)."""

    def __init__(self, model, observation, dims: dict[str, int]) -> None:
        fns = [model.f_discrete, model.f_outputs, observation.h, observation.r_diag]
        stem = "fused_" + "_".join(f.name() for f in fns)
        defines = "".join(f"#define {k} {int(v)}\n" for k, v in sorted(dims.items()))
        work = "\n  ".join(f"{f.name()}_work(&sz_arg, &sz_res, &sz_iw, &sz_w); if (sz_iw + 1 > iw_max) iw_max = sz_iw + 1; "
                           f"if (sz_w + 1 > w_max) w_max = sz_w + 1;" for f in fns)
        src = (_KERNEL.replace("@STEM@", stem).replace("@ENUM@", ", ".join(FUSED_ARRAYS))
               .replace("@PENUM@", ", ".join("Q_" + q for q in FUSED_PARAMS)).replace("@WORK@", work)
               .replace("@F_STEP@", fns[0].name()).replace("@F_OUT@", fns[1].name())
               .replace("@F_H@", fns[2].name()).replace("@F_R@", fns[3].name())
               .replace("@FINISHED@", str(STATUS_FINISHED)).replace("@NONFINITE@", str(STATUS_NONFINITE))
               .replace("@EVENT@", str(STATUS_EVENT)).replace("@BOUNDARY@", str(STATUS_BOUNDARY))
               .replace("@ROWS_FULL@", str(STATUS_ROWS_FULL)))
        src = src.replace('#include "' + stem + '.h"\n', '#include "' + stem + '.h"\n' + defines, 1)
        self._fn = None
        #: why there is no compiled loop (None when there is one): the batched engine then steps
        #: the trials with its numpy fallback, about 3x slower
        self.failure: str | None = None
        try:
            lib_path = compile_library(fns, stem, header=True, extra_sources={"fused.c": src},
                                       flags=_CFLAGS)
            if lib_path is None:
                self.failure = "no C compiler (none on PATH or $CC, or TELEONUDGE_JIT=0)"
            else:
                lib = _LIBS.get(str(lib_path))
                if lib is None:
                    lib = _LIBS[str(lib_path)] = ctypes.CDLL(str(lib_path))
                fn = getattr(lib, f"{stem}_advance")
                fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
                fn.restype = ctypes.c_int
                self._fn = fn
        except (OSError, RuntimeError, AttributeError, subprocess.SubprocessError) as exc:
            # a compiler that is there but fails is a defect to see, not a silent 3x slowdown
            detail = getattr(exc, "stderr", None)
            if isinstance(detail, bytes):
                detail = detail.decode(errors="replace")
            tail = f"; compiler said: {detail.strip()[-800:]}" if detail else ""
            self.failure = f"{type(exc).__name__}: {exc}{tail}"
            warnings.warn(f"could not build the fused trial loop {stem!r} ({self.failure}); the batched engine "
                          "steps the trials with its numpy fallback (the same numbers, about 3x slower)",
                          RuntimeWarning, stacklevel=2)
        self.compiled = self._fn is not None

    def advance(self, rows: np.ndarray, table: np.ndarray) -> None:
        """Step ``rows`` (int64 slot indices) with the arrays whose addresses ``table`` holds."""
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        if self._fn(int(rows.size), rows.ctypes.data, table.ctypes.data) != 0:
            raise MemoryError("the fused trial loop could not allocate its work arrays")
