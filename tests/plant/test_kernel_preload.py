"""Compiled kernels are loaded when the plant is built, not inside the running loop: a numba
disk-cache load costs tens of milliseconds (a missed 1 kHz deadline in a live plant, a stall in
a timed trial). A trial after construction adds no signature to the perception, contact or
fused-loop kernels."""

from __future__ import annotations

import pytest

from teleonudge.plant import mujoco_plant as MP
from teleonudge.plant import perception as P
from teleonudge.plant import teleop as T
from teleonudge.plant._jit import COMPILED
from teleonudge.plant.runtime import LockstepRuntime, TrialSpec

pytestmark = pytest.mark.skipif(not COMPILED, reason="needs numba")


def _kernels() -> dict:
    out = {n: getattr(P, n) for n in ("_pose_fault", "_noisy_tag_pose", "_track", "_tags_in_view", "_noisy_tag_poses",
                                      "_noisy_tag_poses_diag", "_stack_faults", "_published_pose")}
    out.update({n: getattr(MP, n) for n in ("_part_contacts", "_gather_poses")})
    if T.fused_available():
        out["_teleop_run_table"] = T._teleop_run_table
    return out


def test_a_trial_loads_no_kernel_after_construction(tmp_path):
    kernels = _kernels()
    rt = LockstepRuntime(TrialSpec(operator="follower", duration=3.0, seed=0, out=tmp_path))
    before = {n: {str(s) for s in k.signatures} for n, k in kernels.items()}
    assert before["_tags_in_view"] and before["_part_contacts"]  # loaded by the plant's construction
    rt.run()
    after = {n: {str(s) for s in k.signatures} for n, k in kernels.items()}
    assert {n: sorted(after[n] - before[n]) for n in kernels if after[n] != before[n]} == {}
