"""Decisions of the Stackelberg leaders: sanity properties over random states (hypothesis),
the thesis's 4.2 observation, budgets/cool-downs/threshold, the Recommender protocol, the
bilevel leader against the discrete one, and config errors."""

from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleonudge.follower.lqg import TaskPhases, derive_gains
from teleonudge.follower.operator import OperatorParams
from teleonudge.leader.bilevel import BilevelLeader
from teleonudge.leader.config import CandidateGrid, ChoiceRule, CostWeights, LeaderConfig
from teleonudge.leader.stackelberg import StackelbergLeader
from teleonudge.leader.tracker import prior_covariance
from teleonudge.models.config import ConfigError, ParameterError, build
from teleonudge.models.params import TeleopParams
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams, AssistRanges, Cue, Nudge, Outcome, Recommender, TaskSnapshot

PARAMS = TeleopParams.from_config("teleop")
TARGET = np.array([0.60, 0.08, 0.12])
SETTINGS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


@functools.lru_cache(maxsize=None)
def gains():
    grid = [AssistParams(g, w, h, 0.0) for g in (0.0, 1.0, 2.0) for w in (1.0, 1.5, 2.0, 2.5) for h in (0.0, 1.0)]
    return derive_gains(PARAMS, TaskPhases.from_config("insertion"), grid)


def leader(config: LeaderConfig | None = None) -> StackelbergLeader:
    return StackelbergLeader(PARAMS, gains(), config or LeaderConfig.default())


def belief_cov(lead: StackelbergLeader, std: float) -> np.ndarray:
    return prior_covariance(lead.design, OperatorParams(prior_position_std=std, prior_velocity_std=2 * std))


def far_point(lead, handle, std, assist=None, t=0.0):
    assist = assist or AssistParams.base()
    d = lead.design
    x0 = d.rest_state(d.theta(assist, TARGET), np.asarray(handle))
    return lead.point(t, x0, "approach", TARGET, assist, belief_cov=belief_cov(lead, std))


def near_point(lead, std, assist=None, t=0.0):
    assist = assist or AssistParams.base()
    d = lead.design
    ref = TARGET + np.array([0.0, 0.0, 0.03])  # the approach phase's reference
    handle = (ref - d.params.axis_offset()) / assist.workspace_scale
    x0 = d.rest_state(d.theta(assist, TARGET), handle)
    return lead.point(t, x0, "approach", TARGET, assist, belief_cov=belief_cov(lead, std))


handles = st.tuples(*[st.floats(-0.04, 0.04) for _ in range(3)])


@SETTINGS
@given(handle=handles, std=st.floats(0.008, 0.03))
def test_far_and_uncertain_the_chosen_action_lowers_the_predicted_cost(handle, std):
    """Far from the target (12-25 cm) with a large belief spread, some nudge is predicted to help:
    the leader issues one and its predicted J_l is below the no-nudge baseline by at least the
    threshold."""
    lead = leader()
    nd = lead.decide_state(far_point(lead, handle, std))
    diag = nd.diagnostics
    assert diag["issued"] and not nd.is_empty
    assert diag["chosen"]["cost"] < diag["baseline"]["cost"] - lead.config.choice.min_improvement
    assert lead.last.result.cost[lead.last.chosen] == pytest.approx(diag["chosen"]["cost"], rel=1e-8)


@SETTINGS
@given(handle=handles, std=st.floats(0.001, 0.03))
def test_with_all_assistance_costs_very_high_it_chooses_no_nudge(handle, std):
    cfg = LeaderConfig.default()
    cost = dataclasses.replace(cfg.cost, assist_strength=1e6, assist_change=1e6, cue_cost=1e6)
    lead = leader(dataclasses.replace(cfg, cost=cost))
    nd = lead.decide_state(far_point(lead, handle, std))
    assert nd.is_empty and not nd.diagnostics["issued"]
    assert nd.diagnostics["why_none"]


@SETTINGS
@given(handle=handles, std=st.floats(0.001, 0.03))
def test_a_strictly_dominated_candidate_is_never_chosen(handle, std):
    """The force warning carries no information in free space (its observation row does not
    depend on the state) but costs attention: each candidate with it is its twin without it
    plus exactly the cue's cost, and is never chosen."""
    cfg = LeaderConfig.default()
    cands = dataclasses.replace(cfg.candidates, cues=("distance", "force_warning"))
    lead = leader(dataclasses.replace(cfg, candidates=cands))
    nd = lead.decide_state(far_point(lead, handle, std))
    dec = lead.last
    cost = dec.result.cost
    extra = lead.config.cost.cue_cost * lead.catalogue[Cue.force_warning].total_cost * float(np.sum(lead.prediction.discount ** np.arange(101) * 0.01))
    pairs = 0
    for i, cs in enumerate(dec.new_cues):
        if Cue.force_warning in cs:
            twin = [j for j, c2 in enumerate(dec.new_cues) if c2 == cs - {Cue.force_warning}
                    and np.array_equal(dec.candidates.assist[j], dec.candidates.assist[i])]
            assert len(twin) == 1
            assert cost[i] - cost[twin[0]] == pytest.approx(extra, rel=1e-9)
            pairs += 1
    assert pairs > 0
    assert Cue.force_warning not in nd.cues
    assert dec.best is not None and Cue.force_warning not in dec.new_cues[dec.best]


@SETTINGS
@given(seed=st.integers(0, 10_000), threshold=st.floats(0.0, 0.5))
def test_threshold_budgets_and_cooldowns_are_always_respected(seed, threshold):
    """A sequence of decisions every 0.5 s from random states: every issued nudge beats the
    baseline by the threshold; no cue exceeds its modality budget, repeats within its
    cool-down or joins a modality still cooling down; no assistance field changes within its
    cool-down; rejected candidates name their reasons."""
    rng = np.random.default_rng(seed)
    cfg = LeaderConfig.default()
    budgets = dataclasses.replace(cfg.budgets, repeat_cooldown=float(rng.uniform(0, 4)))
    cfg = dataclasses.replace(cfg, choice=ChoiceRule(min_improvement=threshold), budgets=budgets)
    lead = leader(cfg)
    assist = AssistParams.base()
    last_cue: dict[Cue, float] = {}
    last_mod: dict[str, float] = {}
    last_field: dict[str, float] = {}
    spent: dict[str, float] = {m: b.capacity for m, b in cfg.budgets.modalities.items()}
    t_prev = 0.0
    for step in range(6):
        t = 0.5 * step
        for m, b in cfg.budgets.modalities.items():
            spent[m] = min(b.capacity, spent[m] + b.refill_rate * (t - t_prev))
        t_prev = t
        handle = rng.uniform(-0.04, 0.04, 3)
        nd = lead.decide_state(far_point(lead, handle, float(rng.uniform(0.001, 0.02)), assist, t))
        diag = nd.diagnostics
        for rej in diag["rejected"]["assist"] + diag["rejected"]["cues"]:
            assert rej["reasons"]
        if nd.is_empty:
            continue
        assert diag["improvement"] >= threshold - 1e-12
        for c in nd.cues:
            assert t - last_cue.get(c, -np.inf) >= cfg.budgets.repeat_cooldown - 1e-9
            for m, cost in lead.catalogue[c].cost.items():
                assert t - last_mod.get(m.value, -np.inf) >= cfg.budgets.modalities[m.value].cooldown - 1e-9
        for m in cfg.budgets.modalities:
            need = sum(lead.catalogue[c].cost.get(_mod(m), 0.0) for c in nd.cues)
            assert need <= spent[m] + 1e-9
            spent[m] -= need
        for c in nd.cues:
            last_cue[c] = t
            for m in lead.catalogue[c].cost:
                last_mod[m.value] = t
        if nd.assist is not None:
            for f, a, b in zip(ASSIST_FIELDS, nd.assist.as_vector(), assist.as_vector()):
                if a != b:
                    assert t - last_field.get(f, -np.inf) >= cfg.budgets.assist_cooldowns.get(f, 0.0) - 1e-9
                    last_field[f] = t
            assist = nd.assist


def _mod(name):
    from teleonudge.models.vocabulary import Modality

    return Modality(name)


def test_snapshot_budgets_and_cooldowns_are_honoured():
    """A remaining budget of 0 or a modality cool-down reported by the nudge manager removes
    every cue candidate, with the reason in the diagnostics."""
    lead = leader()
    point = far_point(lead, (0.0, 0.0, 0.0), 0.01)
    snap = snapshot_from(lead, point, budgets={"visual": 0.0}, cooldowns={"audio": 1.0})
    lead.decide_state(point, snap)
    diag = lead.last.nudge.diagnostics
    assert all(not cs for cs in lead.last.new_cues)
    reasons = " ".join(r for rej in diag["rejected"]["cues"] for r in rej["reasons"])
    assert "snapshot budget" in reasons


def test_thesis_4_2_distance_cue_when_uncertain_far_from_the_target():
    """The thesis's second limitation (4.2), reproduced as a property of the model: with the
    default cost, far from the target (17 cm) and with a 1 cm belief spread the leader shows the
    distance cue (reducing belief variance is 'mathematically beneficial' there); at the phase
    reference with a 2 mm spread it does not (the marginal benefit is small)."""
    lead = leader()
    far = lead.decide_state(far_point(lead, (0.0, 0.0, 0.0), 0.01))
    assert Cue.distance in far.cues
    rows = far.diagnostics["candidates"]
    chosen = far.diagnostics["chosen"]
    twin = [r for r in rows if r["assist"] == chosen["assist"] and not r["new_cues"]][0]
    # the persuasion view: the cue's benefit is a tighter predicted belief along the target direction
    mine = [r for r in rows if r["assist"] == chosen["assist"] and r["new_cues"] == ["distance"]][0]
    assert mine["posterior_variance"]["discounted_mean_trace"] < twin["posterior_variance"]["discounted_mean_trace"]
    assert mine["terms"]["belief_variance"] < twin["terms"]["belief_variance"]
    lead2 = leader()
    near = lead2.decide_state(near_point(lead2, 0.002))
    assert Cue.distance not in near.cues


def snapshot_from(lead, point, **kw) -> TaskSnapshot:
    lay = lead.design.layout
    x = point.state
    target_pose = np.concatenate([point.target, [1.0, 0, 0, 0]])
    return TaskSnapshot(
        t=point.t, task="insertion", phase=point.phase, ee_position=x[lay["robot_position"]],
        ee_twist=np.concatenate([x[lay["robot_velocity"]], np.zeros(3)]),
        handle_position=x[lay["handle_position"]], handle_twist=np.concatenate([x[lay["handle_velocity"]], np.zeros(3)]),
        target="peg", target_pose=target_pose, assist=point.assist, **kw,
    )


def test_recommender_protocol_snapshot_path_and_json_diagnostics():
    lead = leader()
    assert isinstance(lead, Recommender)
    point = far_point(lead, (0.01, -0.01, 0.0), 0.01)
    snap = snapshot_from(lead, point)
    nd = lead.decide(snap)
    assert isinstance(nd, Nudge) and nd.source == "stackelberg"
    text = json.dumps(dict(nd.diagnostics))
    back = json.loads(text)
    assert back["n_candidates"] == len(back["candidates"]) > 1
    for row in back["candidates"]:
        assert set(row["posterior_variance"]) == {"final_diag", "along_target", "discounted_mean_trace"}
    # the snapshot state is the model state (rest: registers are exact back-extrapolations)
    np.testing.assert_allclose(lead.last.point.state, point.state, atol=1e-12)
    lead.observe(Outcome(decision_time=snap.t, nudge=nd, snapshot=snap, trial_done=True))
    bad = dataclasses.replace(snap, phase="juggle")
    assert "juggle" in lead.decide(bad).diagnostics["why_none"]
    idle = dataclasses.replace(snap, global_state="idle")
    assert lead.decide(idle).is_empty


def test_same_inputs_same_decision():
    a, b = leader(), leader()
    na = a.decide_state(far_point(a, (0.02, 0.0, -0.01), 0.01))
    nb = b.decide_state(far_point(b, (0.02, 0.0, -0.01), 0.01))
    strip = lambda d: {k: v for k, v in d.items() if k not in ("timing_ms",)}  # noqa: E731
    assert strip(dict(na.diagnostics)) == strip(dict(nb.diagnostics))
    assert na.assist == nb.assist and na.cues == nb.cues


@pytest.mark.parametrize("segments, max_iter", [
    (2, 15),
    pytest.param(4, 60, marks=pytest.mark.slow),
])
def test_bilevel_cost_not_above_the_discrete_leaders_and_inside_the_safe_ranges(segments, max_iter):
    """eq. 4.2: IPOPT over a piecewise-constant assistance trajectory, warm-started at the
    discrete choice: its J_l is <= the discrete leader's (at the warm start they agree to
    1e-12: one J_l) and every piece lies in the safe ranges."""
    cfg = LeaderConfig.default()
    cfg = dataclasses.replace(cfg, bilevel=dataclasses.replace(cfg.bilevel, segments=segments, max_iter=max_iter))
    lead = leader(cfg)
    bil = BilevelLeader(lead)
    point = far_point(lead, (0.0, 0.0, 0.0), 0.01)
    res = bil.solve(point)
    disc = res.discrete
    k = disc.best if disc.chosen is not None else 0
    assert res.cost <= float(disc.result.cost[k]) + 1e-9
    assert res.cost < float(disc.result.cost[k])  # and here it strictly improves
    r = AssistRanges.default()
    assert np.all(res.trajectory >= r.lower() - 1e-12) and np.all(res.trajectory <= r.upper() + 1e-12)
    # one J_l: the warm start scored by the bilevel parametrisation equals the discrete cost
    from teleonudge.leader.prediction import CandidateSet

    warm = np.tile(disc.candidates.assist[k, 0], (len(bil.segments), 1))[None]
    cs = CandidateSet(warm, (disc.candidates.cues[k],), bil.segments)
    gidx = lead.prediction.gains.grid_indices(disc.candidates.assist[k, 0][None, :])
    j = lead.prediction.rollout(lead.prediction.prepare(point, cs, gain_index=np.full((1, len(bil.segments)), gidx[0]))).cost[0]
    assert j == pytest.approx(float(disc.result.cost[k]), rel=1e-12)
    if segments == 2:
        nd = bil.decide_state(point)
        assert nd.source == "bilevel" and json.dumps(dict(nd.diagnostics))
        assert nd.diagnostics["cost"] <= nd.diagnostics["discrete_cost"] + 1e-9


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="horizont"):
        build(LeaderConfig, {"horizont": 10}, "leader")
    with pytest.raises(ParameterError, match="discount"):
        LeaderConfig(discount=1.5)
    with pytest.raises(ParameterError, match="candidates.guidance_scale"):
        CandidateGrid(guidance_scale=(0.5,))
    with pytest.raises(ParameterError, match="candidates.cues"):
        CandidateGrid(cues=("telepathy",))
    with pytest.raises(ParameterError, match="cost.variance_lateral"):
        CostWeights(variance_lateral=2.0)
    with pytest.raises(ParameterError, match="engine"):
        LeaderConfig(engine="gpu")
    cfg = LeaderConfig.default()
    assert cfg.horizon == 100 and cfg.budgets.modalities["visual"].capacity > 0
