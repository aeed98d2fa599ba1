"""The follower operator closes the loop in the model-level world (thesis 4.1.2)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teleonudge.follower.lqg import TaskPhases, derive_gains
from teleonudge.follower.operator import OperatorParams
from teleonudge.follower.simulate import simulate_follower
from teleonudge.models.config import ParameterError
from teleonudge.models.params import TeleopParams
from teleonudge.models.teleop import StateLayout

BASE = TeleopParams.from_config()
TARGET = np.array([0.55, 0.05, 0.20])  # 11 cm from the robot's start, 5 cm lower


def run(delay: float, seed: int, task: str = "insertion", target=TARGET, duration=20.0, operator=None):
    params = dataclasses.replace(BASE, delay=delay)
    phases = TaskPhases.from_config(task)
    gains = derive_gains(params, phases)
    return params, phases, simulate_follower(params, phases, gains, operator or OperatorParams(), target,
                                             np.random.default_rng(seed), duration)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reaches_every_phase_without_delay(seed):
    """No communication delay: every phase reference of the insertion task (free space) is
    reached within its tolerance, in order, and the task completes within 10 s (the thesis's
    insertion limit is 3 min; the model-matched follower is far quicker)."""
    params, phases, trial = run(0.0, seed)
    assert trial.completed_at is not None and trial.completed_at < 10.0
    entered = trial.phase_entered_at
    assert all(e is not None for e in entered) and list(entered) == sorted(entered)
    lay = StateLayout(3, 0)
    final = trial.states[-1, lay["robot_position"]]
    assert np.linalg.norm(final - (TARGET + np.array(phases["retract"].reference_offset))) <= phases["retract"].tolerance


@pytest.mark.parametrize("seed", [0, 1])
def test_stable_at_the_configured_delay(seed):
    """At the configured delay (20 ms each way) the follower completes the task and, holding at
    the last reference for a further 20 s, stays there: no growth of velocity or error."""
    params, phases, trial = run(BASE.delay, seed, duration=40.0)
    assert trial.completed_at is not None and trial.completed_at < 12.0
    lay = StateLayout(3, params.delay_steps)
    # re-run without stopping to watch the hold
    from teleonudge.follower.simulate import simulate_follower as sim

    gains = derive_gains(params, phases)
    full = sim(params, phases, gains, OperatorParams(), TARGET, np.random.default_rng(seed), 30.0, stop_when_done=False)
    ref = TARGET + np.array(phases["retract"].reference_offset)
    err = np.linalg.norm(full.states[:, lay["robot_position"]] - ref, axis=1)
    speed = np.linalg.norm(full.states[:, lay["robot_velocity"]], axis=1)
    last, before = slice(-500, None), slice(-1000, -500)  # the last 5 s and the 5 s before
    assert np.max(err[-1000:]) < 0.01  # it holds the reference
    # no growth: jitter from motor and process noise stays at its level
    assert np.sqrt(np.mean(speed[last] ** 2)) < 1.5 * np.sqrt(np.mean(speed[before] ** 2))
    assert np.sqrt(np.mean(err[last] ** 2)) < 1.5 * np.sqrt(np.mean(err[before] ** 2)) + 1e-3


def test_pick_and_place_phases_follow_their_targets():
    """Gearbox phases refer to the pick pose, then the place pose."""
    targets = {"pick": np.array([0.50, -0.05, 0.20]), "place": np.array([0.40, 0.08, 0.22])}
    params, phases, trial = run(BASE.delay, 3, task="gearbox", target=targets, duration=30.0)
    assert trial.completed_at is not None
    lay = StateLayout(3, params.delay_steps)
    k_transport = int(round(trial.phase_entered_at[phases.index("transport")] / params.dt))
    at_grasp = trial.states[k_transport, lay["robot_position"]]
    assert np.linalg.norm(at_grasp - targets["pick"]) <= phases["grasp"].tolerance + 1e-3


def test_same_seed_same_trajectory_and_reaction_delay():
    _, _, a = run(BASE.delay, 7, duration=3.0)
    _, _, b = run(BASE.delay, 7, duration=3.0)
    _, _, c = run(BASE.delay, 8, duration=3.0)
    assert np.array_equal(a.states, b.states) and np.array_equal(a.forces, b.forces)
    assert not np.array_equal(a.states, c.states)
    slow = OperatorParams(reaction_delay=0.05, motor_noise_std=0.0, motor_noise_fraction=0.0)
    _, _, d = run(BASE.delay, 7, duration=2.0, operator=slow)
    # for the first 5 steps the operator still applies the initial holding force
    assert np.allclose(d.forces[:5], d.forces[0]) and not np.allclose(d.forces[5], d.forces[0])
    with pytest.raises(ParameterError, match=r"reaction_delay = 0\.015 s is not a whole number of steps"):
        run(BASE.delay, 7, duration=0.1, operator=OperatorParams(reaction_delay=0.015))
