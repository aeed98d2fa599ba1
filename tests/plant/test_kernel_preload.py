"""Compiled kernels are loaded when the plant and its log writers are built, not inside the
running loop: a numba disk-cache load costs tens of milliseconds (a missed 1 kHz deadline in a
live plant, a stall in a timed trial). A trial after construction adds no signature to the
perception, contact, fused-loop or log-formatting kernels."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from teleonudge.plant._jit import COMPILED

pytestmark = pytest.mark.skipif(not COMPILED, reason="needs numba")

# run in a fresh process: in this one earlier tests have loaded the kernels already, and a check
# here would pass whatever construction does
_TRIAL_SCRIPT = textwrap.dedent("""
    import json, sys, tempfile
    from teleonudge.plant import _logfmt as F
    from teleonudge.plant import mujoco_plant as MP
    from teleonudge.plant import perception as P
    from teleonudge.plant import teleop as T
    from teleonudge.plant.runtime import LockstepRuntime, TrialSpec

    kernels = {n: getattr(P, n) for n in ("_pose_fault", "_noisy_tag_pose", "_track", "_tags_in_view",
                                          "_noisy_tag_poses", "_noisy_tag_poses_diag", "_stack_faults",
                                          "_published_pose")}
    kernels.update({n: getattr(MP, n) for n in ("_part_contacts", "_gather_poses")})
    kernels.update(block_fault=F.block_fault, _format_block=F._format_block)
    if T.fused_available():
        kernels["_teleop_run_table"] = T._teleop_run_table

    def signatures():
        return {n: sorted(str(s) for s in k.signatures) for n, k in kernels.items()}

    fresh = signatures()
    rt = LockstepRuntime(TrialSpec(operator="follower", duration=1.0, seed=0, out=tempfile.mkdtemp()))
    built = signatures()
    rt.run()
    after = signatures()
    print(json.dumps({"fresh": fresh, "built": built,
                      "added": {n: sorted(set(after[n]) - set(built[n])) for n in kernels if after[n] != built[n]}}))
""")


def test_a_trial_loads_no_kernel_after_construction():
    out = subprocess.run([sys.executable, "-c", _TRIAL_SCRIPT], capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert all(not s for s in got["fresh"].values())  # nothing loaded before the plant is built
    for name in ("_tags_in_view", "_part_contacts", "block_fault", "_format_block"):
        assert got["built"][name], name  # loaded by the plant's and the writers' construction
    assert got["added"] == {}
