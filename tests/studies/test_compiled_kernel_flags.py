"""The compiled batch libraries and the fused trial loop (studies/compiled.py) are built with
speed-only flags (``-fno-math-errno -fno-semantic-interposition``) and the fused loop reuses the
Smith predictor's first step as the belief's own step: neither may change a bit. References:
CasADi's virtual machine (an independent evaluator of the same expression graph) and the fused
loop as it was before (plain ``-O2``, the belief step computed on its own)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from teleonudge.models.observation import ObservationParams
from teleonudge.models.symbolic import DEFAULT_FLAGS, find_compiler
from teleonudge.studies import batch, cache, compiled
from teleonudge.studies.compiled import BatchObservation, BatchOutputs, BatchStep
from teleonudge.studies.participants import draw_participants
from teleonudge.studies.protocol import TrialSpec
from teleonudge.studies.trial import TrialJob
from teleonudge.studies.world import ModelLevelConfig, task_world

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="no C compiler: the numpy fallback is used")

#: flags that let the compiler reorder, contract or approximate floating-point arithmetic
_VALUE_CHANGING = ("-ffast-math", "-Ofast", "-funsafe-math-optimizations", "-fassociative-math", "-freciprocal-math",
                   "-ffinite-math-only", "-fno-signed-zeros", "-ffp-contract=fast", "-mfma", "-march", "-mavx2")


def test_the_build_flags_are_speed_only():
    for flags in (compiled._CFLAGS, DEFAULT_FLAGS):
        assert "-fno-math-errno" in flags and "-fno-semantic-interposition" in flags
        assert not [f for f in flags if f.startswith(_VALUE_CHANGING)], flags


def _vm(function, *columns: np.ndarray) -> list[np.ndarray]:
    """CasADi's virtual machine over the rows (the Function's map, no generated code)."""
    out = function.map(columns[0].shape[0])(*[c.T for c in columns])
    out = out if isinstance(out, (list, tuple)) else [out]
    return [np.asarray(o).T for o in out]


@pytest.mark.parametrize("task,peg", [("insertion", "peg_medium"), ("gearbox", "")])
def test_compiled_libraries_equal_the_virtual_machine_over_a_wide_spread(task, peg):
    """400 states from the rest state out to metres and m/s (exp / log1p / tanh tails, underflowing
    softplus terms, deep contact): every output of the step, the outputs, h and diag R is the
    VM's to the last bit (array_equal: a different rounding anywhere is a failure)."""
    w = task_world(task, ModelLevelConfig.load(), peg)
    m = cache.teleop_model(w.params)
    obs = cache.observation_model(w.params, ObservationParams())
    rng = np.random.default_rng(3)
    n = 400
    target = w.to_model(w.mouth_w()) if task == "insertion" else None
    th = np.tile(m.theta(target=target), (n, 1))
    th[:, 0] = rng.uniform(0.0, 2.0, n)
    scale = 10.0 ** rng.uniform(-4, 0.5, (n, 1))  # 1e-4 .. 3 (m, m/s, N)
    x = np.tile(m.rest_state(th[0]), (n, 1)) + scale * rng.standard_normal((n, m.nx))
    rp = m.layout["robot_position"]
    x[: n // 4, rp.start + 2] -= rng.uniform(0.0, 0.2, n // 4)  # a quarter pushed down into contact
    u = 10.0 ** rng.uniform(-3, 1.5, (n, 1)) * rng.standard_normal((n, m.nu))
    phi = rng.uniform(0.0, 1.0, (n, 5))
    step, outs, bo = BatchStep(m), BatchOutputs(m), BatchObservation(obs)
    assert step.compiled and outs.compiled and bo.compiled
    assert np.array_equal(step(x, u, th), _vm(m.f_discrete, x, u, th)[0])
    for got, ref in zip(outs(x, th), _vm(m.f_outputs, x, th)):
        assert np.array_equal(got, ref)
    assert np.array_equal(bo.observe(x, th), _vm(obs.h, x, th)[0])
    assert np.array_equal(bo.noise_var(x, th, phi), _vm(obs.r_diag, x, th, phi)[0])


#: the belief's own step as the fused loop computed it before the reuse (always a separate f_step)
_REUSE = "  if (delay <= 0) f_step(s, post, uexec, thi, mu_next);"
_NO_REUSE = "  f_step(s, post, uexec, thi, mu_next);"


def _logs(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_fused_loop_equals_its_plain_build_without_the_reuse(tmp_path, monkeypatch):
    """Two delayed participants (the predictor runs, so does the reuse) and one insertion trial
    each: the logs of the current fused loop are byte for byte those of the loop built with plain
    ``-O2`` that steps the belief with its own f_step."""
    assert compiled._KERNEL.count(_REUSE) == 1  # the reuse this test undoes is still there
    people = draw_participants(2, np.random.default_rng(5), mismatch=1.0)
    jobs = [TrialJob(TrialSpec(p.participant_id, 1, "insertion", "base", 180.0, 700 + i, peg="peg_medium"), p, "none", "")
            for i, p in enumerate(people)]
    delays: list[int] = []
    advance = batch._Batch._advance

    def recording(self, idx):
        delays.extend(int(d) for d in self.A["DELAY"][idx])
        advance(self, idx)

    monkeypatch.setattr(batch._Batch, "_advance", recording)
    logs = {}
    for name, flags, kernel in (("now", compiled._CFLAGS, compiled._KERNEL),
                                ("before", ("-O2", "-shared", "-fPIC"), compiled._KERNEL.replace(_REUSE, _NO_REUSE))):
        monkeypatch.setattr(batch, "_FUNCS", {})  # build this variant's loop, not a cached one
        monkeypatch.setattr(compiled, "_CFLAGS", flags)
        monkeypatch.setattr(compiled, "_KERNEL", kernel)
        js = [dataclasses.replace(j, out=str(tmp_path / name / str(i))) for i, j in enumerate(jobs)]
        res = batch.run_batch(js)
        assert all(r["kernel"] == "compiled" for r in res)
        logs[name] = _logs(tmp_path / name)
    assert min(delays) >= 1  # both participants react with a delay: the predictor's first step is reused
    assert logs["now"].keys() == logs["before"].keys() and len(logs["now"]) >= 4
    for f, data in logs["now"].items():
        assert data == logs["before"][f], f
