"""Recommenders by name: the Stackelberg leaders are built on a follower model (refused without
one), and a plant-level trial in a recommender mode runs the leader on the trial's own follower
model (the runtime's ``follower_model()``), logging its decisions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from teleonudge.models.config import ConfigError
from teleonudge.studies.recommenders import make_recommender


@pytest.mark.parametrize("name", ["stackelberg", "stackelberg_discrete", "stackelberg_bilevel"])
def test_a_leader_without_a_follower_model_is_refused(name):
    with pytest.raises(ConfigError, match="follower model"):
        make_recommender(name, np.random.default_rng(0))


def test_unknown_recommender_is_refused():
    from teleonudge.models.config import ParameterError

    with pytest.raises(ParameterError, match="recommender"):
        make_recommender("oracle", np.random.default_rng(0))


@pytest.mark.slow
def test_plant_level_trial_runs_the_leader_on_its_follower_model(tmp_path):
    from teleonudge.plant.logs import read_trial_logs
    from teleonudge.studies.participants import model_matched
    from teleonudge.studies.plant_level import run_plant_trial
    from teleonudge.studies.protocol import TrialSpec
    from teleonudge.studies.study import StudyConfig
    from teleonudge.studies.trial import TrialJob

    spec = TrialSpec("P01", 1, "insertion", "full", 180.0, 11, peg="peg_medium")
    job = TrialJob(spec, model_matched("P01"), "stackelberg_discrete", str(tmp_path / "t"), arm="stackelberg_discrete")
    s = run_plant_trial(job, StudyConfig().context(), 6.0)
    assert s["fidelity"] == "plant" and s["decisions"] > 0
    recs = read_trial_logs(tmp_path / "t")["recommender"]
    start = next(r for r in recs if r["kind"] == "trial")
    assert start["recommender"] == "stackelberg_discrete"
    sources = {r["nudge"]["source"] for r in recs if r["kind"] == "decision" and isinstance(r.get("nudge"), dict)}
    assert sources and all("stackelberg" in str(x) for x in sources), sources
    side = json.loads((tmp_path / "t" / "trial.json").read_text())
    assert side["recommender"] == "stackelberg_discrete" and side["mode"] == "full"
    # every nudge stays in force until its successor is distributed: the parameters change at
    # most once per decision (the runtime distributes before it decides, so unheld nudges
    # lapsed to the base set for 0.1 s after every decision: two changes per decision)
    changes = [r for r in recs if r["kind"] == "parameters" and r.get("reason") == "distributed"]
    assert len(changes) <= s["decisions"] + 1, (len(changes), s["decisions"])


def test_plant_sample_covers_every_sample_mode_and_pairs_the_arms():
    from teleonudge.studies.plant_level import plant_sample_jobs
    from teleonudge.studies.study import load_study_config, study_participants

    cfg = load_study_config("studies/quick")
    jobs = plant_sample_jobs(cfg, study_participants(cfg))
    specs = {j.spec.trial_id: j.spec for j in jobs}
    assert sorted(s.mode for s in specs.values()) == ["base", "full"]  # one scheduled trial per sample mode
    by_mode = {m: sorted(j.arm for j in jobs if j.spec.mode == m) for m in ("base", "full")}
    assert by_mode == {"base": ["shared"], "full": sorted(cfg.arms)}  # the recommender trial once per arm
    assert all(s.task == "insertion" and not s.training for s in specs.values())


@pytest.mark.slow
def test_plant_participant_with_a_reaction_delay_completes_the_insertion(tmp_path):
    """The participant's forward model over its reaction delay acts at plant level too: with a
    60 ms delay (the compiled EKF path, which bypasses it, made the gains oscillate: no contact
    in 20 s) the model-matched participant still inserts the peg."""
    import dataclasses

    from teleonudge.studies.participants import model_matched
    from teleonudge.studies.plant_level import run_plant_trial
    from teleonudge.studies.protocol import TrialSpec
    from teleonudge.studies.study import StudyConfig
    from teleonudge.studies.trial import TrialJob

    traits = dataclasses.replace(model_matched("P01"), reaction_delay=0.06)
    spec = TrialSpec("P01", 1, "insertion", "base", 180.0, 300, peg="peg_medium")
    s = run_plant_trial(TrialJob(spec, traits, "none", str(tmp_path / "t"), arm="shared"), StudyConfig().context(), 30.0)
    assert s["success"], s


def test_wall_clock_diagnostics_are_dropped_unless_asked_for():
    from teleonudge.studies.recommenders import WALL_CLOCK_KEYS, _without_wall_clock

    diag = {"timing_ms": {"total": 3.0}, "best": 0, "inner": {"solve_ms": 1.5, "cost": 2.0},
            "candidates": [{"cost": 1.0, "timing_ms": 0.1}]}
    assert _without_wall_clock(diag) == {"best": 0, "inner": {"cost": 2.0}, "candidates": [{"cost": 1.0}]}
    assert WALL_CLOCK_KEYS == {"timing_ms", "solve_ms"}
