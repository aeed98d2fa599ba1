"""Plant level: the follower operator picks the large shaft from its holder and puts it into
its seat (thesis 5.1.2) — seated at full depth within the coordinator's place tolerance, the
coordinator marks it placed — with the contact force at the TCP staying bounded. Before the
seat's lead-in chamfer and the lower shaft grasp (configs/tasks/gearbox.toml), the shaft landed
beside the seat, was pressed there for 30 s until it pivoted 43 deg in the pads, fell after the
release and rolled off the table (seed 0)."""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.plant.runtime import LockstepRuntime, TrialSpec
from teleonudge.plant.teleop import A_MAX_CONTACT

#: [N] largest external-force estimate at the TCP until the shaft is placed: a guard against
#: the arm jamming on the scene (the failing runs: 1-1.7 kN sustained, 7.8 kN peak), not a
#: tight bound. Measured 140 N for seed 0 (a short peak while the arm presses the shaft down
#: the chamfer with its impedance spring; sustained pressing is 5-15 N).
MAX_CONTACT = 200.0
LIMIT = 90.0  # [s] simulated; the shaft was placed at ~17 s (seed 0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0])
def test_follower_places_the_large_shaft_in_its_seat(seed: int) -> None:
    rt = LockstepRuntime(TrialSpec(task="gearbox", operator="follower", duration=LIMIT, seed=seed, out=None))
    rt.begin()
    step = int(round(0.5 / rt.dt))
    while rt.tick < int(round(LIMIT / rt.dt)) and "shaft_large" not in rt.placed:
        rt.advance(rt.tick + step)
    assert "shaft_large" in rt.placed, f"shaft_large not placed within {LIMIT} s (placed {sorted(rt.placed)})"
    # ground truth, not perception: the shaft stands in its seat at full depth
    T = rt.scene.part_pose("shaft_large")
    goal = rt.task.place_pose("shaft_large")[:3, 3]
    seat_r = rt.task.seat_radius("shaft_large")
    assert abs(T[2, 3] - goal[2]) < 0.002  # bottom of the seat, within 2 mm (contact penetration << 1 mm)
    assert np.hypot(*(T[:2, 3] - goal[:2])) < seat_r  # inside the hole, not on the rim
    assert T[2, 2] > np.cos(np.radians(10.0))  # upright within the seat's clearance / depth
    assert float(rt.recorder.acc[A_MAX_CONTACT]) < MAX_CONTACT
    assert "shaft_large" not in rt.coordinator.state.lost
