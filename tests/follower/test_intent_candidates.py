"""A fixed candidate set (CandidatePositions, e.g. the holes of a receptacle) gives the intent
filter exactly the updates a mapping of the same positions gives, and is validated once."""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.follower.intent import CandidatePositions, IntentConfig, IntentFilter
from teleonudge.models.config import ParameterError


@pytest.mark.parametrize("transition", ["uniform", "sequential"])
def test_fixed_candidates_update_like_the_mapping(transition):
    rng = np.random.default_rng(3)
    parts = {f"hole{i}": rng.uniform(-0.3, 0.3, 3) for i in range(5)}
    fixed = CandidatePositions(parts)
    a, b = IntentFilter(IntentConfig(transition=transition)), IntentFilter(IntentConfig(transition=transition))
    for step in range(40):
        x = rng.uniform(-0.3, 0.3, 3)
        v = rng.normal(0.0, 0.05, 3) * (0.0 if step % 6 == 0 else 1.0)
        e1, e2 = a.update(x, v, fixed), b.update(x, v, parts)
        assert e1.part_ids == e2.part_ids and e1.target == e2.target
        assert e1.probabilities.tobytes() == e2.probabilities.tobytes()  # no tolerance: the same floats
        assert e1.entropy == e2.entropy and e1.confidence == e2.confidence
        assert a.likelihood.tobytes() == b.likelihood.tobytes()
    # the general (validating) path reads it as the mapping it is
    e1, e2 = a._update_general(x, v, fixed, None), b._update_general(x, v, parts, None)
    assert e1.probabilities.tobytes() == e2.probabilities.tobytes()


def test_fixed_candidates_are_a_read_only_mapping():
    parts = {"a": [0.1, 0.0, 0.0], "b": (0.0, 0.2, 0.0)}
    fixed = CandidatePositions(parts)
    assert list(fixed) == ["a", "b"] and len(fixed) == 2 and "b" in fixed
    np.testing.assert_array_equal(fixed["b"], [0.0, 0.2, 0.0])
    with pytest.raises(ValueError, match="read-only"):
        fixed.positions[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        fixed["a"][0] = 1.0
    assert len(CandidatePositions({})) == 0


def test_fixed_candidates_refuse_bad_positions_naming_the_part():
    with pytest.raises(ParameterError, match=r"part_positions\['b'\].*NaN"):
        CandidatePositions({"a": [0.0, 0.0, 0.0], "b": [0.0, np.nan, 0.0]})
    with pytest.raises(ParameterError, match="one shape"):
        CandidatePositions({"a": [0.0, 0.0, 0.0], "b": [0.0, 0.0]})
    with pytest.raises(ParameterError, match="mapping"):
        CandidatePositions([[0.0, 0.0, 0.0]])
    f = IntentFilter()
    fixed = CandidatePositions({"a": [0.1, 0.0, 0.0], "b": [0.0, 0.1, 0.0]})
    with pytest.raises(ParameterError, match="ee_position.*NaN"):  # the tool point is still checked
        f.update(np.array([np.nan, 0.0, 0.0]), np.zeros(3), fixed)
    assert f.n_updates == 0
