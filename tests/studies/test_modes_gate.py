"""ModeGate's cue filter: the cues a mode lets through are fixed by the mode and the cue
catalogue (a cue needs the informational channel, and audio or a visual modality)."""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.models.vocabulary import AssistParams, Cue, CueCatalogue, Modality, Nudge, TaskSnapshot
from teleonudge.studies.modes import ModeGate, load_modes


class _AllCues:
    def decide(self, snapshot):
        return Nudge(assist=None, cues=frozenset(Cue), start_time=float(snapshot.t), duration=0.5, source="all")

    def observe(self, outcome):
        pass


@pytest.mark.parametrize("name", list(load_modes().names))
def test_gate_passes_exactly_the_cues_the_mode_allows(name):
    mode = load_modes()[name]
    catalogue = CueCatalogue.default()
    inner = _AllCues() if mode.uses_recommender else None
    gate = ModeGate(mode, inner, AssistParams.base(), catalogue=catalogue)
    out = gate.decide(TaskSnapshot(t=1.0, task="insertion", phase="align", ee_position=np.zeros(3)))
    expected = {c for c in Cue if mode.uses_recommender and mode.info_channel
                and (mode.audio or Modality.visual in catalogue[c].modalities)}
    assert set(out.cues) == expected
    if mode.uses_recommender:
        removed = sorted(c.value for c in set(Cue) - expected)
        assert out.diagnostics.get("removed_by_mode", {}).get("cues", []) == removed
