"""The plant's follower driver on its compiled EKF step equals the numpy reference driver.

The observations of a lockstep insertion trial (the follower engaged, approaching the hole)
are replayed into two drivers with the same seed, one on the compiled kernels
(follower/ekf.py), one on the reference path: forces and beliefs agree to round-off (1e-12:
forces of ~1-15 N, means of ~0.1 m; covariances relative), and both consume the same random
stream (observation noise drawn from the same R, motor noise after it).
"""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.plant.operators import FollowerDriver
from teleonudge.plant.runtime import LockstepRuntime, TrialSpec


def test_compiled_driver_equals_reference_driver():
    rt = LockstepRuntime(TrialSpec(operator="follower", duration=3.0, seed=3, out=None))
    op = rt.operator
    if op.follower is None and op._compiled_functions() is None:
        pytest.skip("numba or a C compiler is unavailable: no compiled path to compare")
    seen = []
    act = op.act

    def recording(obs):
        seen.append(obs)
        return act(obs)

    op.act = recording
    rt.run()
    assert len(seen) > 100  # engaged for more than a second at 100 Hz

    def driver(compiled: bool) -> FollowerDriver:
        return FollowerDriver(op.params, op.phases, op.gains, op.operator_params, np.random.default_rng(11),
                              observation_params=op.obs_model.params, compiled=compiled)

    fast, ref = driver(True), driver(False)
    for obs in seen:
        u_fast, u_ref = fast.act(obs), ref.act(obs)
        np.testing.assert_allclose(u_fast, u_ref, rtol=0, atol=1e-12)
        assert fast.phase == ref.phase
        b_fast, b_ref = fast.follower.belief, ref.follower.belief
        np.testing.assert_allclose(b_fast.mean, b_ref.mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b_fast.cov, b_ref.cov, rtol=0, atol=1e-12 * np.max(np.abs(b_ref.cov)))
    assert fast.follower.compiled is not None and ref.follower.compiled is None
    assert fast.rng.standard_normal() == ref.rng.standard_normal()
