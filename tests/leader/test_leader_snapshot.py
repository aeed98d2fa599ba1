"""What the plant feeds the leader: snapshots in the world frame {W}, contact wrenches, active
nudges, budgets and cool-downs — mapped, sanitised and guarded; the belief tracker against the
follower's own EKF functions; the memoised prediction against a fresh one."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from teleonudge.follower.ekf import ekf_predict, ekf_update
from teleonudge.follower.lqg import TaskPhases, derive_gains
from teleonudge.follower.operator import OperatorParams
from teleonudge.leader import kernels
from teleonudge.leader.bilevel import BilevelLeader
from teleonudge.leader.config import Guards, LeaderConfig, SnapshotFrame
from teleonudge.leader.prediction import PredictionModel
from teleonudge.leader.stackelberg import StackelbergLeader
from teleonudge.leader.tracker import _rpy, prior_covariance, propagate_covariance
from teleonudge.models.config import ParameterError
from teleonudge.models.params import TeleopParams
from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistParams, Cue, Nudge, TaskSnapshot

PARAMS = TeleopParams.from_config("teleop")
TARGET = np.array([0.60, 0.08, 0.12])
WS = ASSIST_FIELDS.index("workspace_scale")


@functools.lru_cache(maxsize=None)
def gains():
    grid = [AssistParams(g, w, h, 0.0) for g in (0.0, 1.0, 2.0) for w in (1.0, 1.5, 2.0, 2.5) for h in (0.0, 1.0)]
    return derive_gains(PARAMS, TaskPhases.from_config("insertion"), grid)


def leader(config: LeaderConfig | None = None) -> StackelbergLeader:
    return StackelbergLeader(PARAMS, gains(), config or LeaderConfig.default())


def model_state(lead, handle, assist=None):
    assist = assist or AssistParams.base()
    d = lead.design
    return d.rest_state(d.theta(assist, TARGET), np.asarray(handle, dtype=float))


def world_snapshot(lead, x, target=TARGET, t=0.0, assist=None, **kw) -> TaskSnapshot:
    """The snapshot the plant would send for model state ``x``: robot pose, twist and target in
    {W} (through the leader's [leader.snapshot] frame), handle in the device frame."""
    lay = lead.design.layout
    rot = _rpy(lead.config.snapshot.base_rpy_deg)
    p = np.asarray(lead.config.snapshot.base_position)
    return TaskSnapshot(
        t=t, task="insertion", phase="approach", ee_position=rot @ x[lay["robot_position"]] + p,
        ee_twist=np.concatenate([rot @ x[lay["robot_velocity"]], np.zeros(3)]),
        handle_position=x[lay["handle_position"]], handle_twist=np.concatenate([x[lay["handle_velocity"]], np.zeros(3)]),
        target="peg", target_pose=np.concatenate([rot @ target + p, [1.0, 0.0, 0.0, 0.0]]),
        assist=assist or AssistParams.base(), **kw)


# ---- the belief tracker --------------------------------------------------------------------------


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("cues", [frozenset(), frozenset({Cue.distance, Cue.alignment_linear})])
def test_tracker_propagation_equals_the_follower_ekf_functions(monkeypatch, compiled, cues):
    """propagate_covariance (compiled, and the numpy fallback) steps the covariance exactly as
    follower.ekf's ekf_predict + ekf_update (Joseph form) with the same frozen matrices: equal to
    1e-12 relative (round-off of the non-Joseph form: measured <= 4e-15), 1 to 60 steps."""
    if compiled and not kernels.available():
        pytest.skip("numba not installed")
    if not compiled:
        monkeypatch.setattr(kernels, "available", lambda: False)
    lead = leader()
    d, obs = lead.design, lead.observation
    th = d.theta(AssistParams(1.0, 1.5, 0.5, 0.0), TARGET)
    x = model_state(lead, (0.02, -0.03, 0.01))
    a, q, c = d.jacobians(x, np.zeros(d.nu), th)[0], d.process_noise_cov(th), obs.jacobian(x, th)
    r, y = obs.noise_cov(x, th, obs.phi(cues)), obs.observe(x, th)
    p0 = prior_covariance(d, OperatorParams())
    ref = p0
    for k in range(1, 61):
        ref = ekf_predict(x, ref, np.zeros(d.nu), lambda z, v: z, lambda z, v: a, q)[1]
        ref = ekf_update(x, ref, y, lambda z: y, lambda z: c, r).cov
        if k in (1, 7, 60):
            got = propagate_covariance(p0, a, q, c, r, k)
            assert np.max(np.abs(got - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_tracker_refuses_a_non_positive_innovation_covariance():
    lead = leader()
    nx = lead.design.nx
    c = np.zeros((2, nx))
    c[0, 0] = 1.0
    with pytest.raises(ParameterError, match="positive definite"):
        propagate_covariance(np.zeros((nx, nx)), np.eye(nx), np.zeros((nx, nx)), c, np.zeros((2, 2)), 3)


# ---- the snapshot mapping ------------------------------------------------------------------------


def test_a_snapshot_in_a_moved_and_rotated_world_frame_gives_the_model_level_decision():
    """With the model frame {B} 20 cm off and rotated 30 deg about z in {W}, the snapshot path maps
    back to the model state and target (1e-12) and decides exactly what the model-level entry
    point decides on the same state (costs to 1e-12)."""
    cfg = LeaderConfig.default()
    cfg = dataclasses.replace(cfg, snapshot=SnapshotFrame(base_position=(0.2, -0.1, 0.05), base_rpy_deg=(0.0, 0.0, 30.0)))
    a, b = leader(cfg), leader(cfg)
    x = model_state(a, (0.01, -0.02, 0.005))
    x[a.design.layout["handle_velocity"]] = [0.05, 0.0, -0.02]
    x[a.design.layout["robot_velocity"]] = [0.03, 0.01, 0.0]
    # registers as the mapper fills them (constant-velocity back-extrapolation)
    x = a.mapper.state(world_snapshot(a, x))
    nd = a.decide(world_snapshot(a, x))
    np.testing.assert_allclose(a.last.point.state, x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.last.point.target, TARGET, rtol=0, atol=1e-12)
    point = b.point(0.0, x, "approach", TARGET, AssistParams.base(), belief_cov=prior_covariance(b.design, b.operator))
    nb = b.decide_state(point)
    np.testing.assert_allclose(a.last.result.cost, b.last.result.cost, rtol=1e-12, atol=0)
    assert nd.assist == nb.assist and nd.cues == nb.cues


def test_a_snapshot_the_mapping_cannot_explain_gives_no_nudge():
    """A robot pose 0.5 m from where the model's mapping puts it (a wrong snapshot frame) is
    refused with the reason; so is a snapshot without a target or with NaN."""
    lead = leader()
    x = model_state(lead, (0.0, 0.0, 0.0))
    snap = world_snapshot(lead, x)
    bad = dataclasses.replace(snap, ee_position=snap.ee_position + [0.5, 0.0, 0.0])
    nd = lead.decide(bad)
    assert nd.is_empty and "max_mapping_residual" in nd.diagnostics["why_none"]
    assert "target" in lead.decide(dataclasses.replace(snap, target_pose=None)).diagnostics["why_none"]
    nan = dataclasses.replace(snap, contact_wrench=np.array([np.nan, 0, 0, 0, 0, 0]))
    assert "non-finite" in lead.decide(nan).diagnostics["why_none"]
    assert "n_candidates" in lead.decide(snap).diagnostics  # the consistent one is decided on


def test_cues_of_active_nudges_are_on_display_and_not_candidates():
    """A distance cue that the nudge manager reports active is in the observation model of every
    candidate and is not offered again; an expired one is neither."""
    lead = leader()
    x = model_state(lead, (0.0, 0.0, 0.0))
    shown = Nudge(assist=None, cues=frozenset({Cue.distance}), start_time=0.0, duration=2.0, source="other")
    lead.decide(world_snapshot(lead, x, t=1.0, active_nudges=(shown,)))
    assert Cue.distance in lead.last.point.active_cues
    assert all(Cue.distance in cs for cs in lead.last.candidates.cues)
    assert all(Cue.distance not in cs for cs in lead.last.new_cues)
    later = leader()
    later.decide(world_snapshot(later, x, t=3.0, active_nudges=(shown,)))
    assert Cue.distance not in later.last.point.active_cues
    assert any(Cue.distance in cs for cs in later.last.new_cues)


def test_snapshot_budgets_and_cooldowns_are_sanitised():
    """A NaN budget counts as none left (no visual cue is offered), an unknown key is ignored, a
    NaN cool-down counts as still cooling down; the diagnostics say so."""
    lead = leader()
    x = model_state(lead, (0.0, 0.0, 0.0))
    snap = world_snapshot(lead, x, budgets={"visual": math.nan, "haptic_channel": 1.0}, cooldowns={"guidance_scale": math.nan})
    nd = lead.decide(snap)
    notes = " ".join(nd.diagnostics["inputs"]["notes"])
    assert "visual" in notes and "haptic_channel" in notes and "guidance_scale" in notes
    visual = {c for c in Cue if "visual" in {m.value for m in lead.catalogue[c].cost}}
    assert all(not (cs & visual) for cs in lead.last.new_cues)
    now = AssistParams.base().as_vector()
    g = ASSIST_FIELDS.index("guidance_scale")
    assert np.all(lead.last.candidates.assist[:, 0, g] == now[g])


# ---- the guards ------------------------------------------------------------------------------------


def test_no_workspace_change_that_jumps_the_commanded_pose_beyond_the_guard():
    """With the handle 40 mm from its origin a workspace change of 0.5 would move the commanded
    robot pose by 20 mm at once: rejected (> max_command_jump 10 mm) with the reason; at the
    origin the same change is a candidate."""
    lead = leader()
    far = lead.point(0.0, model_state(lead, (0.04, 0.0, 0.0)), "approach", TARGET, AssistParams.base(),
                     belief_cov=prior_covariance(lead.design, lead.operator))
    dec = lead.evaluate(far)
    now = AssistParams.base().as_vector()
    jumps = np.abs(dec.candidates.assist[:, 0, WS] - now[WS]) * 0.04
    assert np.all(jumps <= lead.config.guards.max_command_jump + 1e-12)
    reasons = [r for rej in dec.nudge.diagnostics["rejected"]["assist"] for r in rej["reasons"]]
    assert any(r.startswith("command jump") for r in reasons)
    origin = lead.point(0.0, model_state(lead, (0.0, 0.0, 0.0)), "approach", TARGET, AssistParams.base(),
                        belief_cov=prior_covariance(lead.design, lead.operator))
    assert np.any(lead.evaluate(origin).candidates.assist[:, 0, WS] != now[WS])


def test_in_contact_no_assistance_change_is_issued():
    """A contact force of 12 N (above contact_force_gate) leaves only the parameters in force,
    with and without cues; the reason names the gate and the force is in the diagnostics."""
    lead = leader()
    x = model_state(lead, (0.0, 0.0, 0.0))
    nd = lead.decide(world_snapshot(lead, x, contact_wrench=np.array([0.0, 0.0, -12.0, 0.0, 0.0, 0.0])))
    now = AssistParams.base().as_vector()
    assert np.all(lead.last.candidates.assist[:, 0, :] == now)
    assert nd.assist is None
    reasons = [r for rej in nd.diagnostics["rejected"]["assist"] for r in rej["reasons"]]
    assert reasons and all(any(r.startswith("contact") for r in rej["reasons"]) for rej in nd.diagnostics["rejected"]["assist"])
    assert nd.diagnostics["inputs"]["contact_force"] == pytest.approx(12.0)


def test_guards_are_validated():
    with pytest.raises(ParameterError, match="guards.max_command_jump"):
        Guards(max_command_jump=-1.0)
    with pytest.raises(ParameterError, match="guards.contact_force_gate"):
        Guards(contact_force_gate=float("nan"))
    assert Guards(max_command_jump=math.inf).max_command_jump == math.inf


def test_the_bilevel_first_segment_honours_cooldowns_and_guards():
    """Right after a workspace change (its 3 s cool-down running) and with the handle 40 mm from
    its origin, the bilevel leader's first segment keeps the workspace scale in force; the other
    fields stay inside the safe ranges."""
    cfg = LeaderConfig.default()
    cfg = dataclasses.replace(cfg, bilevel=dataclasses.replace(cfg.bilevel, segments=2, max_iter=6))
    lead = leader(cfg)
    bil = BilevelLeader(lead)
    lead.ledger.commit(0.0, (), ["workspace_scale"])
    point = lead.point(0.5, model_state(lead, (0.0, 0.0, 0.0)), "approach", TARGET, AssistParams.base(),
                       belief_cov=prior_covariance(lead.design, lead.operator))
    res = bil.solve(point)
    assert res.trajectory[0, WS] == AssistParams.base().workspace_scale
    lo, hi = lead.ranges.lower(), lead.ranges.upper()
    assert np.all(res.trajectory >= lo - 1e-12) and np.all(res.trajectory <= hi + 1e-12)
    lead2 = leader(cfg)
    bil2 = BilevelLeader(lead2)
    point2 = lead2.point(0.0, model_state(lead2, (0.04, 0.0, 0.0)), "approach", TARGET, AssistParams.base(),
                         belief_cov=prior_covariance(lead2.design, lead2.operator))
    res2 = bil2.solve(point2)
    jump = abs(res2.trajectory[0, WS] - AssistParams.base().workspace_scale) * 0.04
    assert jump <= cfg.guards.max_command_jump + 1e-9


# ---- the memoised prediction -----------------------------------------------------------------------


def test_memoised_prepare_equals_a_fresh_prediction_model():
    """The state-independent part is memoised per candidate set: preparing a second state with
    the same set gives every array a fresh prediction model gives (exactly)."""
    lead = leader()
    cov = prior_covariance(lead.design, lead.operator)
    p1 = lead.point(0.0, model_state(lead, (0.0, 0.0, 0.0)), "approach", TARGET, AssistParams.base(), belief_cov=cov)
    cands = lead.evaluate(p1).candidates
    x2 = model_state(lead, (0.03, -0.01, 0.02))
    x2[lead.design.layout["handle_velocity"]] = [0.1, -0.05, 0.0]
    p2 = lead.point(0.0, x2, "approach", TARGET, AssistParams.base(), belief_mean=x2 + 1e-3, belief_cov=0.5 * cov)
    memo = lead.prediction.prepare(p2, cands)
    fresh_pm = PredictionModel(lead.design, lead.observation, lead.gains, lead.operator, lead.config.cost,
                               lead.config.horizon, lead.config.discount, ranges=lead.ranges, base=lead.base,
                               cue_costs=lead.prediction.cue_costs)
    fresh = fresh_pm.prepare(p2, cands)
    for f in dataclasses.fields(memo):
        a, b = getattr(memo, f.name), getattr(fresh, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        elif isinstance(a, list):
            for u, v in zip(a, b):
                np.testing.assert_array_equal(u, v, err_msg=f.name)
    np.testing.assert_array_equal(lead.prediction.rollout(memo).cost, fresh_pm.rollout(fresh).cost)
