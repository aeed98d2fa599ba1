"""Sequence planner (thesis 4.3.2, eqs. 4.22–4.23) against brute force and hand computation."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from teleonudge.models.config import ParameterError
from teleonudge.models.planner import InadmissibleSequenceError, SequencePlanner

# A fixture with the thesis gearbox's structure (5.1.2): two shafts, three gears; every gear
# after its shaft, plus an interlock: the small gear meshes with the large one, so it goes in
# after it. Positions are a plausible table layout in {W} [m] (parts in front of the fixture).
PARTS = ("shaft_large", "shaft_small", "gear_large", "gear_medium", "gear_small")
PREDECESSORS = {
    "gear_large": ["shaft_large"],
    "gear_medium": ["shaft_small"],
    "gear_small": ["shaft_small", "gear_large"],  # interlock with gear_large
}
PICK = {
    "shaft_large": [0.55, -0.25, 0.05],
    "shaft_small": [0.62, 0.22, 0.05],
    "gear_large": [0.35, 0.30, 0.02],
    "gear_medium": [0.30, -0.32, 0.02],
    "gear_small": [0.70, 0.02, 0.02],
}
PLACE = {
    "shaft_large": [0.48, -0.04, 0.10],
    "shaft_small": [0.48, 0.06, 0.10],
    "gear_large": [0.47, -0.04, 0.13],
    "gear_medium": [0.49, 0.06, 0.13],
    "gear_small": [0.50, 0.01, 0.12],
}


@pytest.fixture(scope="module")
def planner() -> SequencePlanner:
    return SequencePlanner(PARTS, PICK, PLACE, PREDECESSORS)


def _consistent_sets() -> list[frozenset[str]]:
    out = []
    for r in range(len(PARTS) + 1):
        for combo in itertools.combinations(PARTS, r):
            s = set(combo)
            if all(set(PREDECESSORS.get(p, ())) <= s for p in s):
                out.append(frozenset(combo))
    return out


def _brute_force(x0, placed):
    """Independent reference: enumerate every permutation of the remaining parts (in the
    planner's part order, so the first optimum found is the lexicographically first one),
    keep the admissible ones, cost them with eq. 4.22/4.23 written out directly."""
    x0 = np.asarray(x0, float)
    remaining = [p for p in PARTS if p not in placed]
    best, best_seq = math.inf, None
    for perm in itertools.permutations(remaining):
        s, ok = set(placed), True
        for p in perm:
            if not set(PREDECESSORS.get(p, ())) <= s:
                ok = False
                break
            s.add(p)
        if not ok:
            continue
        x, cost = x0, 0.0
        for p in perm:
            pick, place = np.asarray(PICK[p]), np.asarray(PLACE[p])
            cost += math.dist(x, pick) + math.dist(pick, place)
            x = place
        if cost < best - 1e-9:
            best, best_seq = cost, perm
    return best, best_seq


START_POSES = [[0.4, 0.0, 0.3], [0.0, 0.0, 0.0], *PLACE.values(), [0.9, -0.5, 0.2]]


def test_gearbox_fixture_has_the_expected_start_states():
    # order ideals of the precedence poset: 0..5 parts placed; sanity of the fixture itself
    sets = _consistent_sets()
    assert frozenset() in sets and frozenset(PARTS) in sets
    assert frozenset({"gear_small", "shaft_small"}) not in sets  # interlock needs gear_large
    assert len(sets) == 11  # counted by hand from the Hasse diagram


@pytest.mark.parametrize("x0", START_POSES)
def test_plan_equals_brute_force_for_every_start_state(planner, x0):
    for placed in _consistent_sets():
        ref_cost, ref_seq = _brute_force(x0, placed)
        plan = planner.plan(x0, placed)
        if not ref_seq:  # all placed
            assert plan.sequence == () and plan.cost == 0.0
            continue
        # costs are sums of ~10 distances of O(1 m): 1e-12 m is round-off level
        assert plan.cost == pytest.approx(ref_cost, abs=1e-12)
        assert plan.sequence == ref_seq
        assert planner.sequence_cost(x0, placed, plan.sequence) == pytest.approx(plan.cost, abs=1e-12)
        assert planner.recommend(x0, placed) == ref_seq[0]
        # marginal cost of each admissible first part = best brute-force plan starting with it
        for k in planner.admissible(placed):
            x1 = np.asarray(PLACE[k])
            first = math.dist(x0, PICK[k]) + math.dist(PICK[k], PLACE[k])
            rest, _ = _brute_force(x1, placed | {k})
            rest = 0.0 if rest == math.inf else rest
            assert planner.marginal_cost(x0, placed, k) == pytest.approx(first + rest, abs=1e-12)
            assert planner.suboptimality(x0, placed, k) >= 0.0


def test_random_layouts_equal_brute_force():
    rng = np.random.default_rng(7)
    for _ in range(20):
        pick = {p: rng.uniform(-0.5, 0.5, 3) for p in PARTS}
        place = {p: rng.uniform(-0.5, 0.5, 3) for p in PARTS}
        pl = SequencePlanner(PARTS, pick, place, PREDECESSORS)
        x0 = rng.uniform(-0.5, 0.5, 3)
        best = math.inf
        for perm in itertools.permutations(PARTS):
            try:
                best = min(best, pl.sequence_cost(x0, (), perm))
            except InadmissibleSequenceError:
                continue
        assert pl.cost_to_go(x0) == pytest.approx(best, abs=1e-12)


def test_admissibility_hand_cases(planner):
    assert planner.admissible() == {"shaft_large", "shaft_small"}
    assert planner.admissible({"shaft_small"}) == {"shaft_large", "gear_medium"}
    # gear_small needs shaft_small AND gear_large (interlock)
    assert not planner.is_admissible("gear_small", {"shaft_small"})
    assert not planner.is_admissible("gear_small", {"shaft_small", "shaft_large"})
    assert planner.is_admissible("gear_small", {"shaft_small", "shaft_large", "gear_large"})
    assert planner.admissible(PARTS) == frozenset()


def test_costs_hand_computed_on_a_line():
    # three parts on the x axis; picks at 1, 2, 3; place of each at 0; b after a.
    pick = {"a": [1, 0, 0], "b": [2, 0, 0], "c": [3, 0, 0]}
    place = {"a": [0, 0, 0], "b": [0, 0, 0], "c": [0, 0, 0]}
    pl = SequencePlanner(["a", "b", "c"], pick, place, {"b": ["a"]})
    # eq. 4.22 from x=0: to pick (|k|) + pick->place (|k|) = 2k
    assert pl.step_cost([0, 0, 0], "c") == pytest.approx(6.0)
    assert pl.step_cost([0, 4, 0], "a") == pytest.approx(math.hypot(1, 4) + 1)
    # every order costs 2+4+6 = 12 from the origin (each trip starts at 0)
    assert pl.sequence_cost([0, 0, 0], (), ["a", "b", "c"]) == pytest.approx(12.0)
    assert pl.sequence_cost([0, 0, 0], (), ["c", "a", "b"]) == pytest.approx(12.0)
    # from x0 = (3,0,0): c first costs 0+3, then a: 1+1, b: 2+2 -> 9; a first: 2+1 +4 +6 = 13
    assert pl.marginal_cost([3, 0, 0], (), "c") == pytest.approx(9.0)
    assert pl.marginal_cost([3, 0, 0], (), "a") == pytest.approx(13.0)
    assert pl.plan([3, 0, 0]).sequence == ("c", "a", "b")
    assert pl.suboptimality([3, 0, 0], (), "a") == pytest.approx(4.0)
    with pytest.raises(InadmissibleSequenceError, match="'b' is not admissible.*'a'"):
        pl.sequence_cost([0, 0, 0], (), ["b", "a", "c"])
    with pytest.raises(InadmissibleSequenceError, match="'b' is not admissible"):
        pl.marginal_cost([0, 0, 0], (), "b")
    with pytest.raises(InadmissibleSequenceError, match="already placed"):
        pl.sequence_cost([0, 0, 0], {"a"}, ["a"])


def test_memo_is_shared_across_queries(planner):
    planner.plan([0.4, 0.0, 0.3])
    n = len(planner._memo)
    planner.plan([0.1, 0.2, 0.3])  # other start pose: same (S, last) subproblems
    assert len(planner._memo) == n
    # 2^n * n is the upper bound on (S, last) states; order ideals keep it far smaller
    assert n <= (1 << len(PARTS)) * len(PARTS)


def test_bad_input_is_refused():
    with pytest.raises(ParameterError, match="cycle: a -> b -> a|cycle: b -> a -> b"):
        SequencePlanner(["a", "b"], {"a": [0, 0, 0], "b": [1, 0, 0]}, {"a": [0, 0, 0], "b": [0, 0, 0]},
                        {"a": ["b"], "b": ["a"]})
    with pytest.raises(ParameterError, match=r"pick\[a\] must be finite"):
        SequencePlanner(["a"], {"a": [np.nan, 0, 0]}, {"a": [0, 0, 0]})
    with pytest.raises(ParameterError, match=r"place\[a\] must be a 3-vector"):
        SequencePlanner(["a"], {"a": [0, 0, 0]}, {"a": [0, 0]})
    with pytest.raises(ParameterError, match="predecessors\\[a\\] names unknown"):
        SequencePlanner(["a"], {"a": [0, 0, 0]}, {"a": [0, 0, 0]}, {"a": ["z"]})
    with pytest.raises(ParameterError, match="positions missing"):
        SequencePlanner(["a", "b"], {"a": [0, 0, 0]}, {"a": [0, 0, 0], "b": [0, 0, 0]})
    pl = SequencePlanner(PARTS, PICK, PLACE, PREDECESSORS)
    with pytest.raises(InadmissibleSequenceError, match="inconsistent.*gear_large"):
        pl.plan([0, 0, 0], {"gear_large"})
    with pytest.raises(ParameterError, match="unknown"):
        pl.admissible({"housing"})
