"""HSMM phase inference on demonstrations produced by the follower model itself (4.1.2)."""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.follower.hsmm import HSMMFilter
from teleonudge.follower.lqg import TaskPhases, derive_gains
from teleonudge.follower.operator import OperatorParams
from teleonudge.follower.phase_inference import (
    HsmmPhaseSource,
    PhaseInferenceParams,
    demonstrations_from_trials,
    train_phase_model,
)
from teleonudge.follower.simulate import simulate_follower
from teleonudge.models.config import ParameterError
from teleonudge.models.params import TeleopParams
from teleonudge.models.teleop import TeleopModel

BASE = TeleopParams.from_config()


@pytest.fixture(scope="module")
def trials():
    phases = TaskPhases.from_config("insertion")
    gains = derive_gains(BASE, phases)
    rng = np.random.default_rng(0)
    targets = [np.array([0.45, 0.0, 0.25]) + rng.uniform([-0.1, -0.1, -0.08], [0.1, 0.1, -0.02]) for _ in range(8)]
    runs = [simulate_follower(BASE, phases, gains, OperatorParams(), t, np.random.default_rng(i), 20.0) for i, t in enumerate(targets)]
    return phases, gains, targets, runs


def test_hsmm_trained_on_follower_demonstrations_labels_new_trials(trials):
    """Supervised HSMM from 6 labelled follower trials; on 2 held-out trials (new targets and
    noise) the filtered phase at the HSMM rate (10 Hz) matches the ground truth >= 90% of the
    time."""
    phases, gains, targets, runs = trials
    model = TeleopModel(BASE)
    params = PhaseInferenceParams()
    assert all(r.completed_at is not None for r in runs)
    hsmm = train_phase_model(demonstrations_from_trials(runs[:6], model, phases, targets[:6], params), phases, params)
    for run, target in zip(runs[6:], targets[6:]):
        demo = demonstrations_from_trials([run], model, phases, [target], params)[0]
        f = HSMMFilter(hsmm)
        est = np.array([f.update(y).phase for y in demo.features])
        assert np.mean(est == demo.labels) >= 0.9


def test_hsmm_observer_runs_online_beside_a_follower(trials):
    """The HSMM as an online observer of a follower that switches phases on its own belief:
    it tracks the true phase >= 80% of the 100 Hz steps (it updates at 10 Hz and lags each
    switch by up to a filter step)."""
    phases, gains, targets, runs = trials
    model = TeleopModel(BASE)
    params = PhaseInferenceParams()
    hsmm = train_phase_model(demonstrations_from_trials(runs, model, phases, targets, params), phases, params)
    observer = HsmmPhaseSource(hsmm, model, phases, params)
    run = simulate_follower(BASE, phases, gains, OperatorParams(), np.array([0.52, -0.04, 0.21]),
                            np.random.default_rng(50), 20.0, follower_phases="belief", observer=observer)
    assert run.completed_at is not None
    truth = np.array(phases.names)[run.phase_index]
    assert np.mean(np.array(run.observer_phase) == truth) >= 0.8


def test_phase_inference_validation():
    with pytest.raises(ParameterError, match="must divide the model rate 100 Hz"):
        PhaseInferenceParams(rate_hz=30.0).decimation(0.01)
    with pytest.raises(ParameterError, match="d_max must be an integer >= 1"):
        PhaseInferenceParams(d_max=0)
