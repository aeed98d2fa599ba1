"""One expression, two evaluators.

The teleoperation and observation models are written once against the small :class:`Ops`
interface below and evaluated either symbolically (:class:`CasadiOps`: CasADi SX column vectors,
from which Functions and exact Jacobians are built) or numerically over a batch
(:class:`NumpyOps`: arrays of shape (B, n), one row per parameter vector) — so the leader's
batched rollouts and the compiled CasADi functions cannot drift apart. Tests check the two
evaluators agree to round-off.

Conventions: a *vector* is CasADi (n, 1) or numpy (B, n); a *scalar* is CasADi (1, 1) or numpy
(B, 1); a *matrix* (small, for the per-axis exact discretisation) is CasADi (m, m) or numpy
(B, m, m).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["Ops", "CasadiOps", "NumpyOps", "expm_taylor", "expm_squarings", "CompiledFunction", "compile_function",
           "compile_library", "find_compiler"]


class Ops:
    """The operations the model expressions use."""

    def rotate(self, rot: np.ndarray, v: Any) -> Any:  # rot: numeric (n, n)
        raise NotImplementedError

    def sumsq(self, v: Any) -> Any:
        raise NotImplementedError

    def split(self, v: Any, sizes: Sequence[int]) -> list[Any]:
        raise NotImplementedError

    def concat(self, parts: Sequence[Any]) -> Any:
        raise NotImplementedError

    def component(self, v: Any, i: int) -> Any:
        raise NotImplementedError

    def stack_scalars(self, parts: Sequence[Any]) -> Any:
        raise NotImplementedError

    def zeros(self, n: int, like: Any) -> Any:
        raise NotImplementedError

    def const(self, values: np.ndarray, like: Any) -> Any:
        """A numeric n-vector broadcast like ``like`` (vector)."""
        raise NotImplementedError

    def matrix(self, rows: Sequence[Sequence[Any]], like: Any) -> Any:
        raise NotImplementedError

    def entry(self, m: Any, r: int, c: int) -> Any:
        raise NotImplementedError

    def matmul(self, a: Any, b: Any) -> Any:
        raise NotImplementedError

    def eye(self, m: int, like: Any) -> Any:
        raise NotImplementedError

    # elementwise functions
    sqrt: Any
    exp: Any
    tanh: Any
    log1p: Any
    fabs: Any

    def fmax(self, a: Any, b: Any) -> Any:
        raise NotImplementedError

    # smooth helpers shared by the models -------------------------------------------------

    def sigmoid(self, s: Any) -> Any:
        """Logistic function, written with tanh so that it is stable for large |s|."""
        return 0.5 * (1.0 + self.tanh(0.5 * s))

    def softmin(self, a: Any, b: Any, width: float) -> Any:
        """-width * log(exp(-a/width) + exp(-b/width)): a smooth min(a, b), evaluated stably."""
        return 0.5 * (a + b - self.fabs(a - b)) - width * self.log1p(self.exp(-self.fabs(a - b) / width))

    def softplus(self, s: Any, width: float) -> Any:
        """width * log(1 + exp(s / width)), evaluated stably (never overflows)."""
        z = s / width
        return width * (self.fmax(z, 0.0) + self.log1p(self.exp(-self.fabs(z))))


class CasadiOps(Ops):
    sqrt = staticmethod(ca.sqrt)
    exp = staticmethod(ca.exp)
    tanh = staticmethod(ca.tanh)
    log1p = staticmethod(ca.log1p)
    fabs = staticmethod(ca.fabs)

    def fmax(self, a: Any, b: Any) -> Any:
        return ca.fmax(a, b)

    def rotate(self, rot: np.ndarray, v: Any) -> Any:
        if rot.shape == (1, 1):
            return float(rot[0, 0]) * v
        return ca.mtimes(ca.DM(rot), v)

    def sumsq(self, v: Any) -> Any:
        return ca.sumsqr(v)

    def split(self, v: Any, sizes: Sequence[int]) -> list[Any]:
        out, i = [], 0
        for s in sizes:
            out.append(v[i : i + s])
            i += s
        return out

    def concat(self, parts: Sequence[Any]) -> Any:
        return ca.vertcat(*parts)

    def component(self, v: Any, i: int) -> Any:
        return v[i]

    def stack_scalars(self, parts: Sequence[Any]) -> Any:
        return ca.vertcat(*parts)

    def zeros(self, n: int, like: Any) -> Any:
        return ca.SX.zeros(n, 1)

    def const(self, values: np.ndarray, like: Any) -> Any:
        return ca.DM(np.asarray(values, dtype=float).reshape(-1, 1))

    def matrix(self, rows: Sequence[Sequence[Any]], like: Any) -> Any:
        return ca.vertcat(*[ca.horzcat(*r) for r in rows])

    def entry(self, m: Any, r: int, c: int) -> Any:
        return m[r, c]

    def matmul(self, a: Any, b: Any) -> Any:
        return ca.mtimes(a, b)

    def eye(self, m: int, like: Any) -> Any:
        return ca.SX.eye(m)


class NumpyOps(Ops):
    sqrt = staticmethod(np.sqrt)
    exp = staticmethod(np.exp)
    tanh = staticmethod(np.tanh)
    log1p = staticmethod(np.log1p)
    fabs = staticmethod(np.abs)

    def fmax(self, a: Any, b: Any) -> Any:
        return np.maximum(a, b)

    def rotate(self, rot: np.ndarray, v: Any) -> Any:
        if rot.shape == (1, 1):
            return float(rot[0, 0]) * v
        return v @ rot.T

    def sumsq(self, v: Any) -> Any:
        return np.sum(v * v, axis=-1, keepdims=True)

    def split(self, v: Any, sizes: Sequence[int]) -> list[Any]:
        out, i = [], 0
        for s in sizes:
            out.append(v[:, i : i + s])
            i += s
        return out

    def concat(self, parts: Sequence[Any]) -> Any:
        batch = max(np.shape(p)[0] for p in parts)
        return np.concatenate([np.broadcast_to(p, (batch, np.shape(p)[1])) for p in parts], axis=1)

    def component(self, v: Any, i: int) -> Any:
        return v[:, i : i + 1]

    def stack_scalars(self, parts: Sequence[Any]) -> Any:
        return self.concat(parts)

    def zeros(self, n: int, like: Any) -> Any:
        return np.zeros((np.shape(like)[0], n))

    def const(self, values: np.ndarray, like: Any) -> Any:
        return np.asarray(values, dtype=float).reshape(1, -1)

    def matrix(self, rows: Sequence[Sequence[Any]], like: Any) -> Any:
        batch = np.shape(like)[0]
        m = len(rows)
        out = np.empty((batch, m, len(rows[0])))
        for r, row in enumerate(rows):
            for c, val in enumerate(row):
                out[:, r, c] = np.broadcast_to(np.asarray(val, dtype=float).reshape(-1), (batch,))
        return out

    def entry(self, m: Any, r: int, c: int) -> Any:
        return m[:, r, c : c + 1]

    def matmul(self, a: Any, b: Any) -> Any:
        return np.matmul(a, b)

    def eye(self, m: int, like: Any) -> Any:
        return np.broadcast_to(np.eye(m), (np.shape(like)[0], m, m)).copy()


def expm_squarings(norm_bound: float, target: float = 0.25) -> int:
    """Number of squarings s so that ``norm_bound / 2**s <= target``."""
    if norm_bound <= target:
        return 0
    return int(math.ceil(math.log2(norm_bound / target)))


def expm_taylor(ops: Ops, a: Any, squarings: int, order: int = 12, like: Any = None) -> Any:
    """exp(a) by scaling and squaring with a Taylor polynomial, written in ``ops`` so that it is
    differentiable symbolically (CasADi) and batched (numpy).

    With ``||a|| / 2**squarings <= 1/4`` and order 12 the truncation error is below
    (1/4)^13 / 13! ~ 2e-18 relative before squaring; the squarings amplify round-off by about
    2**squarings. ``squarings`` is fixed at build time from a bound on ||a|| over the parameter
    box (see :func:`expm_squarings`), which keeps the expression graph branch-free.
    """
    m = a.shape[-1]
    scaled = a * (1.0 / 2.0**squarings)
    eye = ops.eye(m, like)
    # Horner form: I + X (I + X/2 (I + X/3 (...)))
    acc = eye
    for k in range(order, 0, -1):
        acc = eye + ops.matmul(scaled, acc) * (1.0 / k)
    for _ in range(squarings):
        acc = ops.matmul(acc, acc)
    return acc


def find_compiler() -> str | None:
    """The C compiler for generated code: $CC, else cc/gcc/clang on PATH; None when there is none
    or ``TELEONUDGE_JIT=0`` (which turns compiled CasADi code off everywhere)."""
    import shutil

    if os.environ.get("TELEONUDGE_JIT", "1").strip().lower() in ("0", "off", "false", "no"):
        return None
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cache_dir() -> Path:
    root = os.environ.get("TELEONUDGE_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "teleonudge"
    )
    return Path(root) / "casadi"


#: Compiler flags that change no value of generated code, only its speed.
#: ``-fno-semantic-interposition``: CasADi's helpers (``casadi_sq``, ``casadi_fabs``,
#: ``casadi_log1p``, ``casadi_fmax``) are global functions, which in a ``-fPIC`` library are
#: otherwise called through the PLT and never inlined (another library could interpose them).
#: ``-fno-math-errno``: the compiler need not keep ``errno`` up to date, so the math functions are
#: pure to it and a repeated ``exp`` / ``log1p`` / ``tanh`` of the same argument — generated code
#: recomputes many — is evaluated once (the same function of the same argument: the same bits);
#: ``sqrt`` is the correctly rounded ``sqrtsd`` without its errno branch. Nothing that reorders or
#: contracts arithmetic: no fast-math, no ``-ffp-contract=fast`` (and without ``-march`` baseline
#: x86-64 has no FMA instruction to contract into), no ``-march`` (the cache may be shared between
#: machines; its key does not include the CPU).
EXACT_SPEED_FLAGS = ("-fno-math-errno", "-fno-semantic-interposition")

#: no fast-math: generated code performs the virtual machine's operations in its order
DEFAULT_FLAGS = ("-O1", *EXACT_SPEED_FLAGS, "-fPIC", "-shared")


def compile_library(functions: Sequence[ca.Function], stem: str, *, header: bool = False,
                    extra_sources: Mapping[str, str] | None = None, flags: Sequence[str] = DEFAULT_FLAGS) -> Path | None:
    """Generate the C code of ``functions`` into one file ``<stem>.c`` (with ``<stem>.h`` if
    ``header``), compile it with ``extra_sources`` (file name -> C source, e.g. a loop calling
    the generated functions) into a shared library, once per machine, and return its path.

    The library is named by the SHA-256 of all sources, the compiler, the flags and the CasADi
    version under ``$TELEONUDGE_CACHE/casadi`` (default ``~/.cache/teleonudge``); later processes
    only load it, concurrent ones race harmlessly (atomic rename). Returns None when there is no
    compiler (:func:`find_compiler`); raises OSError / RuntimeError / SubprocessError when
    generation or compilation fails (the caller keeps its fallback)."""
    import hashlib
    import subprocess
    import tempfile

    cc = find_compiler()
    if cc is None:
        return None
    extra = dict(extra_sources or {})
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{stem}.c", {"with_header": bool(header)})
        for f in functions:
            cg.add(f)
        cg.generate(str(Path(tmp)) + os.sep)
        sources = [Path(tmp) / f"{stem}.c"]
        digest = hashlib.sha256(sources[0].read_bytes())
        if header:
            digest.update((Path(tmp) / f"{stem}.h").read_bytes())
        for fname, text in sorted(extra.items()):
            (Path(tmp) / fname).write_text(text)
            sources.append(Path(tmp) / fname)
            digest.update(fname.encode() + text.encode())
        digest.update(cc.encode() + " ".join(flags).encode() + ca.__version__.encode())
        cache = _cache_dir()
        lib = cache / f"{stem}_{digest.hexdigest()[:24]}.so"
        if not lib.is_file():
            cache.mkdir(parents=True, exist_ok=True)
            tmp_lib = Path(tempfile.mkstemp(dir=cache, suffix=".so.tmp")[1])
            try:
                subprocess.run([cc, *flags, *map(str, sources), "-o", str(tmp_lib), "-lm"], check=True, cwd=tmp,
                               capture_output=True, timeout=600)
                os.replace(tmp_lib, lib)  # atomic: concurrent processes may race, both are fine
            finally:
                if tmp_lib.exists():
                    tmp_lib.unlink()
    return lib


def compile_function(function: ca.Function) -> ca.Function | None:
    """The same Function as generated C code, compiled once per machine and cached
    (:func:`compile_library`). Returns None — the caller keeps the virtual machine — when no
    compiler is found, ``TELEONUDGE_JIT=0``, or compilation fails (a warning says why).
    Compiled and VM evaluation agree to round-off (tests compare them)."""
    import subprocess
    import warnings

    name = function.name()
    try:
        lib = compile_library([function], name)
        return None if lib is None else ca.external(name, str(lib))
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        warnings.warn(f"could not compile CasADi function {name!r} ({exc}); using the virtual machine", stacklevel=2)
        return None


class CompiledFunction:
    """A CasADi Function evaluated through its FunctionBuffer: inputs are copied into
    preallocated arrays bound by memory views and the outputs are read back, which avoids
    CasADi's per-call conversion of numpy arrays (tens of microseconds).

    Hot functions are compiled: after ``jit_after`` calls (default 1000, env
    ``TELEONUDGE_JIT_AFTER``; 0 = at once, negative or ``TELEONUDGE_JIT=0`` = never) the function
    is generated as C and compiled (:func:`compile_function`, cached on disk, so later
    processes only load it) in a background thread — the caller keeps evaluating on the VM and
    switches at the first call after the library is ready, so a 1 kHz loop never waits for a
    compiler. The SX virtual machine costs ~10-70 ns per instruction here,
    compiled code ~30x less (the RK4 state Jacobian: ~87 us -> ~3 us). Being lazy keeps
    short-lived models (tests, one-off queries) from paying a compile. Generated code performs
    the same operations in the same order as the VM (no fast-math), so results agree to the
    last bit on x86-64 (tested).

    Outputs are densified at construction (sparse Jacobians become dense arrays). Not
    thread-safe: one instance per thread (the buffers are shared state).
    """

    def __init__(self, function: ca.Function, as_matrix: bool = False, jit_after: int | None = None) -> None:
        self._as_matrix = as_matrix
        ins = function.sx_in() if function.is_a("SXFunction") else function.mx_in()
        outs = [ca.densify(o) for o in function.call(ins)]
        self.function = ca.Function(function.name(), ins, outs, function.name_in(), function.name_out())
        if jit_after is None:
            jit_after = int(os.environ.get("TELEONUDGE_JIT_AFTER", "1000"))
        self._jit_after = jit_after
        self._calls = 0
        self.compiled = False
        self._ready: ca.Function | None = None  # set by the background compile
        f = self.function
        self._in = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._out = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._shape_out = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
        self._bind(f)
        if jit_after == 0:
            self.compile()

    def _bind(self, f: ca.Function) -> None:
        self._evaluator = f  # keeps an external library alive
        self._buffer, self._eval = f.buffer()
        for i, a in enumerate(self._in):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self._out):
            self._buffer.set_res(i, memoryview(r))

    def compile(self) -> bool:
        """Switch to compiled code now, blocking (if a compiler is available); True on success."""
        if not self.compiled:
            compiled = compile_function(self.function)
            if compiled is not None:
                self._bind(compiled)
                self.compiled = True
        self._jit_after = -1  # do not try again
        return self.compiled

    def _compile_in_background(self) -> None:
        import threading

        self._jit_after = -1

        def work() -> None:
            self._ready = compile_function(self.function)

        threading.Thread(target=work, name=f"jit-{self.function.name()}", daemon=True).start()

    def __call__(self, *args: Any) -> list[np.ndarray]:
        """Evaluate; returns fresh arrays: (rows, cols) if ``as_matrix`` or the output has
        several columns, else vectors (n,)."""
        if len(args) != len(self._in):
            raise TypeError(f"{self.function.name()} takes {len(self._in)} arguments, got {len(args)}")
        for buf, a in zip(self._in, args):
            buf[:] = np.ravel(a)  # raises on a size mismatch
        if self._jit_after > 0:
            self._calls += 1
            if self._calls >= self._jit_after:
                self._compile_in_background()
        elif self._ready is not None and not self.compiled:
            self._bind(self._ready)  # the background compile finished: switch (same results)
            self.compiled = True
        self._eval()
        out = []
        for r, (rows, cols) in zip(self._out, self._shape_out):
            if cols == 1 and not self._as_matrix:
                out.append(r.copy())
            else:
                out.append(r.reshape((rows, cols), order="F").copy())
        return out
