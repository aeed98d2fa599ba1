"""The fast paths of the parameter records the nudge manager handles at every decision: they
build exactly what the validating constructor builds, and still refuse what it refuses."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from teleonudge.models.config import ParameterError
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams, AssistRanges, Nudge, TaskSnapshot
from teleonudge.plant.nudge import NudgeConfig, NudgeManager

RANGES = AssistRanges.default()


def _fields(p: AssistParams) -> tuple:
    return tuple((n, type(getattr(p, n)), getattr(p, n)) for n in ASSIST_FIELDS) + (p.ranges,)


@pytest.mark.parametrize("changes", [{}, {"insertion_helper_gain": 1.0}, {"guidance_scale": 2, "workspace_scale": 0.5},
                                     {"haptic_resistance_scale": np.float64(0.25)}])
def test_replace_builds_what_the_dataclass_replace_builds(changes):
    p = AssistParams(guidance_scale=0.5, workspace_scale=1.5, haptic_resistance_scale=1.0)
    fast, reference = p.replace(**changes), dataclasses.replace(p, **changes)
    assert _fields(fast) == _fields(reference)  # values, their types (floats) and the ranges
    assert fast == reference and fast.ranges is p.ranges


@pytest.mark.parametrize("changes, field", [({"workspace_scale": 9.0}, "workspace_scale"),
                                            ({"guidance_scale": math.nan}, "guidance_scale"),
                                            ({"haptic_resistance_scale": "x"}, "haptic_resistance_scale"),
                                            ({"insertion_helper_gain": 2.0, "guidance_scale": -1.0}, "guidance_scale")])
def test_replace_refuses_what_the_constructor_refuses(changes, field):
    p = AssistParams()
    with pytest.raises(ParameterError, match=field):
        p.replace(**changes)
    with pytest.raises(ParameterError, match=field):  # the same first error as a full validation
        dataclasses.replace(p, **changes)


def test_replace_of_a_non_assist_field_validates_everything():
    wide = AssistRanges(workspace_scale=(0.5, 10.0))
    p = AssistParams(workspace_scale=8.0, ranges=wide)
    with pytest.raises(ParameterError, match="workspace_scale"):
        p.replace(ranges=RANGES)
    with pytest.raises(TypeError, match="unexpected keyword argument 'gain'"):
        p.replace(gain=1.0)


def test_clamped_builds_floats_inside_integer_bounds():
    ranges = AssistRanges(guidance_scale=(0, 2), workspace_scale=(1, 3))
    p, changed = AssistParams.clamped({"guidance_scale": 5.0, "workspace_scale": math.nan}, ranges)
    reference = AssistParams(guidance_scale=2.0, workspace_scale=1.0, ranges=ranges)
    assert _fields(p) == _fields(reference)
    assert changed == ("guidance_scale", "workspace_scale")
    assert type(p.guidance_scale) is float and type(p.workspace_scale) is float


def test_as_vector_is_a_new_array_every_call():
    p = AssistParams(guidance_scale=0.5, workspace_scale=2.0)
    v = p.as_vector()
    v[:] = -1.0  # a caller may write into its vector
    np.testing.assert_array_equal(p.as_vector(), [0.5, 2.0, 0.0, 0.0])
    assert p.as_vector() is not p.as_vector()
    assert p == AssistParams(guidance_scale=0.5, workspace_scale=2.0)  # the memo is no field
    assert dataclasses.replace(p, workspace_scale=1.0).as_vector()[1] == 1.0


def test_has_nonfinite_is_answered_once_per_snapshot():
    ok = TaskSnapshot(t=1.0, task="insertion", phase="approach", ee_position=np.zeros(3),
                      object_poses={"peg": np.r_[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]})
    bad = dataclasses.replace(ok, object_poses={"peg": np.r_[0.0, np.inf, 0.0, 1.0, 0.0, 0.0, 0.0]})
    assert not ok.has_nonfinite() and not ok.has_nonfinite()
    assert bad.has_nonfinite() and bad.has_nonfinite()
    assert dataclasses.replace(ok, target_pose=np.r_[np.nan, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]).has_nonfinite()
    assert dataclasses.replace(ok, suboptimality=math.inf).has_nonfinite()
    assert "_nonfinite" not in {f.name for f in dataclasses.fields(ok)}  # the memo is no field


class _Fixed:
    def __init__(self, nudge):
        self.nudge = nudge

    def decide(self, snapshot):
        return self.nudge

    def observe(self, outcome):
        pass


@pytest.mark.parametrize("assist", [AssistParams(guidance_scale=1.5, workspace_scale=2.0),
                                    AssistParams(guidance_scale=1.5, ranges=AssistRanges(guidance_scale=(0.0, 1.0e3))),
                                    AssistParams(guidance_scale=5.0, ranges=AssistRanges(guidance_scale=(0.0, 1.0e3)))])
@pytest.mark.parametrize("start, duration", [(2.0, 0.5), (2, 0.5), (1.0, 99.0), (math.nan, 0.5)])
def test_sanitised_nudge_equals_the_clamped_one(assist, start, duration):
    """A nudge whose parameters were validated against the manager's ranges is passed on as it
    is; any other goes through the clamp — the result is the same either way."""
    nudge = Nudge(assist=assist, cues=frozenset(), start_time=0.0, duration=duration, source="s")
    nudge = dataclasses.replace(nudge, start_time=start) if math.isfinite(start) else nudge
    if not math.isfinite(start):
        object.__setattr__(nudge, "start_time", start)  # a recommender's corrupt start time
    manager = NudgeManager(_Fixed(nudge), NudgeConfig(), RANGES)
    out = manager.decide(TaskSnapshot(t=2.0, task="insertion", phase="approach", ee_position=np.zeros(3)))
    values = {n: float(getattr(assist, n)) for n in ASSIST_FIELDS}
    params, clamped = AssistParams.clamped(values, RANGES)
    assert _fields(out.assist) == _fields(params)
    assert manager.clamps == (1 if clamped else 0)
    assert type(out.start_time) is float and out.start_time == (start if math.isfinite(start) else 2.0)
    assert out.duration == min(duration, NudgeConfig().max_duration)
    assert (out is nudge) == (assist.ranges is RANGES and type(start) is float and math.isfinite(start)
                              and duration <= NudgeConfig().max_duration)


def test_distribution_holds_the_nudge_s_parameters_or_clamps_foreign_ones():
    """In force: the live nudge's parameters (validated against the manager's ranges, so passed
    on as they are); a base set validated against other, wider ranges is clamped into the
    manager's."""
    assist = AssistParams(guidance_scale=1.5, workspace_scale=2.0)
    manager = NudgeManager(_Fixed(Nudge(assist=assist, start_time=2.0, duration=0.5, source="s")), NudgeConfig(), RANGES)
    manager.decide(TaskSnapshot(t=2.0, task="insertion", phase="approach", ee_position=np.zeros(3)))
    dist = manager.distribute(2.1, "engaged", "insertion")
    assert _fields(dist.assist) == _fields(assist) and manager.clamps == 0
    wide = AssistRanges(guidance_scale=(0.0, 10.0))
    manager = NudgeManager(None, NudgeConfig(), RANGES, base=AssistParams(guidance_scale=5.0, ranges=wide))
    dist = manager.distribute(0.0, "engaged", "insertion")
    assert _fields(dist.assist) == _fields(AssistParams(guidance_scale=2.0)) and manager.clamps == 1
