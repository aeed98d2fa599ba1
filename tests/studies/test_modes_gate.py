"""ModeGate's cue filter: the cues a mode lets through are fixed by the mode and the cue
catalogue (a cue needs the informational channel, and audio or a visual modality)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teleonudge.models.vocabulary import AssistParams, Cue, CueCatalogue, Modality, Nudge, TaskSnapshot
from teleonudge.studies.modes import ModeGate, load_modes


class _AllCues:
    def decide(self, snapshot):
        return Nudge(assist=None, cues=frozenset(Cue), start_time=float(snapshot.t), duration=0.5, source="all")

    def observe(self, outcome):
        pass


#: the thesis's modes (5.2): cues only in the two modes with the informational recommender; with
#: the packaged catalogue every cue has a visual form, so each passes there
_PASSED = {"manual": set(), "base": set(), "enhanced_base": set(), "pure_dynamics": set(), "pure_info": set(Cue),
           "full": set(Cue)}
_SNAPSHOT = TaskSnapshot(t=1.0, task="insertion", phase="align", ee_position=np.zeros(3))


@pytest.mark.parametrize("name", list(load_modes().names))
def test_gate_passes_exactly_the_cues_the_mode_allows(name):
    mode = load_modes()[name]
    inner = _AllCues() if mode.uses_recommender else None
    gate = ModeGate(mode, inner, AssistParams.base(), catalogue=CueCatalogue.default())
    out = gate.decide(_SNAPSHOT)
    assert set(out.cues) == _PASSED[name]
    if mode.uses_recommender:
        removed = sorted(c.value for c in set(Cue) - _PASSED[name])
        assert out.diagnostics.get("removed_by_mode", {}).get("cues", []) == removed


@pytest.mark.parametrize("audio, passed", [(True, set(Cue)), (False, set(Cue) - {Cue.clutch})])
def test_an_audio_only_cue_passes_only_with_audio(audio, passed):
    """A cue whose only modality is audio reaches the operator only in a mode with audio."""
    specs = dict(CueCatalogue.default().specs)
    specs[Cue.clutch] = dataclasses.replace(specs[Cue.clutch], cost={Modality.audio: 1.0})
    mode = dataclasses.replace(load_modes()["full"], audio=audio)
    gate = ModeGate(mode, _AllCues(), AssistParams.base(), catalogue=CueCatalogue(specs))
    assert set(gate.decide(_SNAPSHOT).cues) == passed
