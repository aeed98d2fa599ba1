"""Nudge manager (thesis 3.5.2, 4.4): hostile recommenders never move a parameter outside its
safe range; fallbacks are logged; gating; lifetimes; the trial goes on."""

from __future__ import annotations

import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleonudge.models.config import ParameterError
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams, AssistRanges, Cue, Nudge, TaskSnapshot
from teleonudge.plant.logs import RecommenderLogWriter, read_recommender_log
from teleonudge.plant.nudge import NudgeConfig, NudgeManager

RANGES = AssistRanges.default()


def _snap(t=1.0, state="engaged", task="insertion", **kw):
    return TaskSnapshot(t=t, task=task, phase="approach", ee_position=np.zeros(3), global_state=state, **kw)


class Scripted:
    """Returns whatever ``make(t)`` gives (or raises it)."""

    def __init__(self, make):
        self.make = make
        self.seen = 0

    def decide(self, snapshot):
        self.seen += 1
        out = self.make(snapshot.t)
        if isinstance(out, BaseException):
            raise out
        return out

    def observe(self, outcome):
        pass


def _raw(values):
    """A Nudge whose assist is a duck-typed record with arbitrary (even invalid) numbers."""
    return Nudge(assist=types.SimpleNamespace(**dict(zip(ASSIST_FIELDS, values))), cues=frozenset(), start_time=0.0, duration=5.0, source="hostile")


def _inside(p: AssistParams) -> bool:
    return all(getattr(RANGES, n)[0] <= getattr(p, n) <= getattr(RANGES, n)[1] for n in ASSIST_FIELDS)


@pytest.mark.parametrize(
    "bad, kind",
    [
        ((np.nan, 1.0, 0.0, 0.0), "fallback"),
        ((0.5, np.inf, 0.0, 0.0), "fallback"),
        ((0.5, -np.inf, 0.0, 0.0), "fallback"),
        ((5.0, 10.0, -3.0, 7.0), "clamp"),
        (RuntimeError("model diverged"), "fallback"),
        ("not a nudge", "fallback"),
    ],
)
def test_hostile_recommenders_never_leave_the_safe_range(tmp_path, bad, kind):
    log = RecommenderLogWriter(tmp_path / "rec.jsonl")
    make = (lambda t: bad) if isinstance(bad, (BaseException, str)) else (lambda t: _raw(bad))
    mgr = NudgeManager(Scripted(make), NudgeConfig(), log=log)
    for k in range(10):
        t = 0.5 * k
        mgr.decide(_snap(t))
        dist = mgr.distribute(t + 0.01, "engaged", "insertion")
        assert _inside(dist.assist)
        if kind == "fallback":
            assert dist.assist == mgr.base
    log.close()
    records = read_recommender_log(tmp_path / "rec.jsonl")
    kinds = {r["kind"] for r in records}
    if kind == "fallback":
        assert mgr.fallbacks == 10 and "fallback" in kinds
    else:
        assert mgr.clamps == 10
        clamp = [r for r in records if r["kind"] == "parameters" and r["clamped"]]
        assert clamp and sorted(clamp[0]["clamped"]) == sorted(ASSIST_FIELDS)
        assert dist.assist.guidance_scale == RANGES.guidance_scale[1]
        assert dist.assist.haptic_resistance_scale == RANGES.haptic_resistance_scale[0]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(None)), min_size=4, max_size=4),
       st.floats(min_value=-1e6, max_value=1e6, allow_nan=False), st.booleans())
def test_random_garbage_is_clamped_or_falls_back(values, duration, raise_it):
    def make(t):
        if raise_it:
            return ValueError("boom")
        vals = [v if v is not None else "x" for v in values]
        try:
            return Nudge(assist=types.SimpleNamespace(**dict(zip(ASSIST_FIELDS, vals))), start_time=t, duration=abs(duration))
        except ParameterError as exc:
            return exc

    mgr = NudgeManager(Scripted(make), NudgeConfig())
    mgr.decide(_snap(2.0))
    dist = mgr.distribute(2.05, "engaged", "insertion")
    assert _inside(dist.assist)


def test_gating_by_state_and_task_mode():
    calls = Scripted(lambda t: Nudge(assist=AssistParams(guidance_scale=1.0), cues=frozenset({Cue.distance}), start_time=t, duration=2.0))
    mgr = NudgeManager(calls, NudgeConfig())
    for state in ("idle", "standby", "home", "awaiting_engagement", "pause"):
        assert mgr.decide(_snap(1.0, state=state)) is None
        d = mgr.distribute(1.0, state, "insertion")
        assert d.gated and d.assist == mgr.base and not d.cues
    assert calls.seen == 0
    assert mgr.decide(_snap(1.0, task="unknown_task")) is None
    n = mgr.decide(_snap(1.0))
    assert n is not None and calls.seen == 1
    d = mgr.distribute(1.1, "engaged", "insertion")
    assert d.assist.guidance_scale == 1.0 and d.cues == {Cue.distance}
    # leaving the active state drops every live nudge
    d = mgr.distribute(1.2, "standby", "insertion")
    assert d.assist == mgr.base and not mgr.active
    with pytest.raises(ParameterError, match="active_states"):
        NudgeConfig(active_states=("engaged", "standby"))
    with pytest.raises(ParameterError, match="decision_rate_hz"):
        NudgeConfig(decision_rate_hz=10.0)


def test_lifetimes_and_expiry():
    mgr = NudgeManager(Scripted(lambda t: Nudge(assist=AssistParams(guidance_scale=0.5), cues=frozenset({Cue.force_warning}),
                                                start_time=t, duration=1.5)), NudgeConfig())
    mgr.decide(_snap(0.0))
    assert mgr.distribute(1.4, "engaged", "insertion").assist.guidance_scale == 0.5
    d = mgr.distribute(1.6, "engaged", "insertion")
    assert d.assist == mgr.base and not d.cues and not d.active


def test_stale_data_falls_back(tmp_path):
    mgr = NudgeManager(Scripted(lambda t: Nudge(assist=AssistParams(guidance_scale=1.0), start_time=t, duration=5.0)), NudgeConfig())
    mgr.decide(_snap(1.0), data_age=5.0)
    assert mgr.fallbacks == 1 and mgr.distribute(1.05, "engaged", "insertion").assist == mgr.base
    bad = _snap(2.0, contact_wrench=np.array([np.nan, 0, 0, 0, 0, 0]))
    mgr.decide(bad)
    assert mgr.fallbacks == 2


def test_trial_goes_on_with_a_raising_recommender(tmp_path):
    """A recommender that always raises: the lockstep trial runs to the end, scripted
    insertion succeeds, every decision fell back and was logged."""
    from teleonudge.plant.runtime import TrialSpec, run_trial

    out = run_trial(TrialSpec(recommender=Scripted(lambda t: RuntimeError("broken")), recommender_name="broken",
                              operator="scripted", duration=8.0, seed=1, out=tmp_path / "trial"))
    assert out["success"] and out["fallbacks"] == out["decisions"] + out["fallbacks"] > 0
    recs = read_recommender_log(tmp_path / "trial" / "recommender.jsonl")
    assert any(r["kind"] == "fallback" and "broken" in r["reason"] for r in recs)


def test_distribution_is_reused_while_the_nudges_in_force_stay_the_same(tmp_path):
    """distribute() returns its last Distribution while the same nudges are live (and the gate is
    unchanged); an expiry, a new decision or the gate closing recompute it; parameter changes
    are logged once each."""
    dyn = AssistParams.base().replace(guidance_scale=1.5)
    log = RecommenderLogWriter(tmp_path / "rec.jsonl")
    mgr = NudgeManager(Scripted(lambda t: Nudge(assist=dyn, cues=frozenset({Cue.force_warning}), start_time=t, duration=1.0, source="s")),
                       log=log)
    d0 = mgr.distribute(0.0, "engaged", "insertion")
    assert mgr.distribute(0.1, "engaged", "insertion") is d0 and d0.assist == mgr.base and not d0.cues
    mgr.decide(_snap(t=0.2))
    d1 = mgr.distribute(0.3, "engaged", "insertion")
    assert d1 is not d0 and d1.assist == dyn and d1.cues == {Cue.force_warning}
    assert mgr.distribute(0.9, "engaged", "insertion") is d1
    d2 = mgr.distribute(1.25, "engaged", "insertion")  # expired at 1.2 s
    assert d2 is not d1 and d2.assist == mgr.base and not d2.active
    d3 = mgr.distribute(1.3, "pause", "insertion")
    assert d3 is not d2 and d3.gated and mgr.distribute(1.4, "pause", "insertion") is d3
    log.close()
    changes = [r for r in read_recommender_log(tmp_path / "rec.jsonl") if r["kind"] == "parameters" and r.get("reason") == "distributed"]
    assert len(changes) == 2  # to the dynamic set and back, once each
