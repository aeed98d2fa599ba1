"""Batches of evaluations of a model's CasADi Functions as compiled C loops.

:class:`BatchFunction` evaluates a CasADi Function (dense column-vector inputs and outputs) for
B argument rows at once: CasADi's own code generator writes the C of the Function (the same
expression graph the model evaluates one state at a time), a small wrapper loops over the
batch, and the shared library is compiled once (``cc -O2``, no fast-math, so the results equal
CasADi's own evaluation to the last bit, which a test checks) and kept in the cache directory
under the hash of its source. Without a C compiler it falls back to evaluating the Function's
``map`` (slower, same numbers).

:class:`BatchStep` is ``f_discrete(x, u, theta)`` of a
:class:`~teleonudge.models.teleop.TeleopModel`; :class:`BatchOutputs` its ``f_outputs(x,
theta)`` (robot command, rendered force, contact force, contact potential, holding force).
"""

from __future__ import annotations

import ctypes
import subprocess

import numpy as np

from teleonudge.models.symbolic import compile_library

__all__ = ["BatchFunction", "BatchStep", "BatchOutputs", "BatchObservation"]

_LIBS: dict[str, ctypes.CDLL] = {}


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
                                   flags=("-O2", "-shared", "-fPIC"))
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
