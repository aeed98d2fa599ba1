"""The lockstep plant's safe workspace box: an operator who pushes the handle straight out of
the device never drives the arm's command out of the mount's workspace box (grown by the
configured margin) — the reference and the logged TCP stay inside, the trial goes on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from teleonudge.plant.runtime import LockstepRuntime, TrialSpec


class _PushOut:
    """A hand that pushes the handle with 20 N straight up, the whole trial: the device's
    0.1 m of travel at s_ws = 1.5 would lift the TCP from 0.165 m to ~0.32 m, above the box."""

    period = 0.01
    done = False

    def reset(self, obs) -> None:  # noqa: ANN001 - the Operator protocol
        pass

    def act(self, obs) -> np.ndarray:  # noqa: ANN001
        return np.array([0.0, 0.0, 20.0, 0.0, 0.0, 0.0])


def test_a_runaway_handle_stops_at_the_workspace_box(tmp_path: Path) -> None:
    rt = LockstepRuntime(TrialSpec(recommender_name="none", operator=_PushOut(), duration=6.0, seed=0, out=tmp_path / "run"))
    lo, hi = rt.arm_gains.workspace_lower, rt.arm_gains.workspace_upper
    out = rt.run()
    arm = pd.read_csv(tmp_path / "run" / "arm.csv", sep=";")
    ref = arm[["ref_x", "ref_y", "ref_z"]].to_numpy()[arm["t"].to_numpy() > 0.2]
    assert np.all(ref >= lo - 1e-12) and np.all(ref <= hi + 1e-12)
    # the push did reach a face (the test would pass vacuously otherwise) and the TCP followed to it
    assert np.isclose(ref[:, 2], hi[2], atol=1e-9).any()
    ee = arm[["ee_x", "ee_y", "ee_z"]].to_numpy()[arm["t"].to_numpy() > 0.2]
    assert np.all(ee >= lo - 0.01) and np.all(ee <= hi + 0.01)  # 1 cm: impedance tracking error
    assert out["end_reason"] == "duration"
