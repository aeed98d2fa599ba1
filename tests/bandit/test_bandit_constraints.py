"""Budgets, cool-downs, C_max and safe ranges are never violated — property tests over random
event streams (hypothesis), checked against an independent replay of the rules."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from teleonudge.bandit.config import BanditConfig
from teleonudge.bandit.info import InfoChannel
from teleonudge.bandit.recommender import BanditRecommender, HeuristicPolicy
from teleonudge.models.vocabulary import AssistRanges, Cue, CueCatalogue, Modality, Outcome, TaskEvent, TaskSnapshot

CONFIG = BanditConfig.load()
# an eager variant: every positive score is issued, so the constraints are what stops cues
EAGER = dataclasses.replace(CONFIG, info=dataclasses.replace(CONFIG.info, threshold=0.0, cost_weight=0.0))
CATALOGUE = CueCatalogue.default()
RANGES = AssistRanges.default()
PHASES = ["approach", "align", "insert", "transport"] * 3 + ["calibration"]
NAN_FIELDS = [None] * 20 + ["ee_position", "ee_twist", "contact_wrench", "target_pose", "handle_workspace_margin",
                           "intent_entropy"]

step_st = st.fixed_dictionaries({
    "dt": st.floats(0.05, 1.5),
    "phase": st.sampled_from(PHASES),
    "dist": st.floats(0.0, 0.6),
    "speed": st.floats(-0.5, 0.5),
    "force": st.floats(0.0, 40.0),
    "torque": st.floats(0.0, 4.0),
    "effort": st.floats(0.0, 30.0),
    "margin": st.floats(-0.3, 1.4),  # out-of-range margins are clipped and reported
    "conf": st.floats(0.3, 1.0),
    "admissible": st.booleans(),
    "subopt": st.floats(-0.1, 0.6),
    "events": st.lists(st.sampled_from(list(TaskEvent)), max_size=2),
    "nan": st.sampled_from(NAN_FIELDS),
    "engaged": st.integers(0, 9).map(lambda k: k > 0),  # 10 % of snapshots not engaged
})


def _snapshot(t: float, s: dict) -> TaskSnapshot:
    ee = np.array([0.4, 0.0, 0.2])
    tgt = ee + np.array([s["dist"], 0.0, 0.0])
    kw = dict(
        t=t, task="gearbox", phase=s["phase"], ee_position=ee,
        ee_twist=[s["speed"], 0.0, 0.0, 0.0, 0.0, 0.0],
        handle_wrench=[s["effort"], 0.0, 0.0, 0.0, 0.0, 0.0],
        handle_workspace_margin=s["margin"],
        contact_wrench=[s["force"], 0.0, 0.0, 0.0, 0.0, s["torque"]],
        target="gear_large", target_pose=np.concatenate([tgt, [0.96, 0.0, 0.28, 0.0]]),
        intent={"gear_large": s["conf"], "gear_small": 1.0 - s["conf"]},
        intent_entropy=-sum(p * math.log(p) for p in (s["conf"], 1 - s["conf"]) if p > 0),
        planner_next="shaft_small", intent_admissible=s["admissible"], suboptimality=s["subopt"],
        global_state="engaged" if s["engaged"] else "idle",
    )
    if s["nan"] == "target_pose":
        kw["target_pose"] = np.full(7, np.nan)
    elif s["nan"] in ("handle_workspace_margin", "intent_entropy"):
        kw[s["nan"]] = math.nan
    elif s["nan"] is not None:
        kw[s["nan"]] = np.full(len(np.atleast_1d(kw[s["nan"]])), np.inf)
    return TaskSnapshot(**kw)


def _replay_info(issues: list[tuple[float, str, Cue | None]], config: BanditConfig) -> None:
    """Independent check of every issued cue against budgets, cool-downs, repeats, C_max."""
    info = config.info
    remaining = {m: info.budgets[m.value].capacity for m in Modality}
    t_prev = None
    last_mod: dict[Modality, float] = {}
    last_cue: dict[Cue, float] = {}
    shown: list[tuple[float, float, float]] = []  # (start, end, cost)
    for t, phase, cue in issues:
        if cue is None:  # a fallback cleared the display (budgets and cool-downs run on)
            shown = []
            continue
        if t_prev is not None:
            for m in Modality:
                b = info.budgets[m.value]
                remaining[m] = min(b.capacity, remaining[m] + b.refill_rate * (t - t_prev))
        t_prev = t
        spec = CATALOGUE[cue]
        for m, cost in spec.cost.items():
            assert cost <= remaining[m] + 1e-9, f"budget.{m.value} violated at t={t}: {cue} costs {cost}, {remaining[m]} left"
            assert t - last_mod.get(m, -math.inf) >= info.budgets[m.value].cooldown - 1e-9, f"cooldown.{m.value} violated at t={t}"
            remaining[m] -= cost
            last_mod[m] = t
        assert t - last_cue.get(cue, -math.inf) >= info.repeat_cooldown - 1e-9, f"repeat of {cue} at t={t}"
        last_cue[cue] = t
        load = sum(c for (s0, e, c) in shown if s0 <= t < e - 1e-12)
        assert load + spec.total_cost <= info.phases[phase].c_max + 1e-9, f"C_max violated at t={t} in {phase}"
        dur = info.warning_duration if spec.kind == "warning" else info.indicator_duration
        shown.append((t, t + dur, spec.total_cost))
        assert all(v >= -1e-9 for v in remaining.values())


def _run_stream(policy, steps: list[dict], config: BanditConfig):
    t = 0.0
    issues, nudges = [], []
    for s in steps:
        t = round(t + s["dt"], 6)
        snap = _snapshot(t, s)
        nudge = policy.decide(snap)
        nudges.append((t, s, nudge))
        issued = nudge.diagnostics.get("info", {}).get("issued")
        if issued:
            issues.append((t, s["phase"], Cue(issued)))
        if "fallback" in nudge.diagnostics:
            issues.append((t, s["phase"], None))
        policy.observe(Outcome(decision_time=t, nudge=nudge, snapshot=snap, events=tuple(s["events"])))
    return issues, nudges


def _check_nudges(nudges, config: BanditConfig) -> None:
    prev = None
    last_change: dict[str, float] = {}
    for t, s, nudge in nudges:
        json.dumps(dict(nudge.diagnostics))  # diagnostics go to the JSONL recommender log as they are
        a = nudge.assist
        assert a is not None
        for name in ("guidance_scale", "workspace_scale", "haptic_resistance_scale", "insertion_helper_gain"):
            lo, hi = getattr(RANGES, name)
            assert lo <= getattr(a, name) <= hi, (name, getattr(a, name))
        fallback = "fallback" in nudge.diagnostics
        if s["nan"] is not None or not s["engaged"] or s["phase"] == "calibration":
            assert fallback, nudge.diagnostics
            assert not nudge.cues and a == nudge.assist.base()
            if s["nan"] is not None and s["engaged"] and s["phase"] != "calibration":
                assert s["nan"] in nudge.diagnostics["fallback"]
        if prev is not None and not fallback:
            for g in ("guidance_scale", "workspace_scale", "haptic_resistance_scale"):
                if getattr(a, g) != getattr(prev, g):
                    left = config.dynamic.cooldown(g) - (t - last_change.get(g, -math.inf))
                    assert left <= 1e-9, f"{g} changed again {t - last_change[g]:.2f} s after its last change"
                    last_change[g] = t
        prev = a


# long random streams: no shrinking (it would take minutes); a failure prints the full stream
NO_SHRINK = (Phase.explicit, Phase.reuse, Phase.generate)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow], phases=NO_SHRINK)
@given(steps=st.lists(step_st, min_size=20, max_size=80), seed=st.integers(0, 2**16))
def test_bandit_recommender_never_violates_budgets_cooldowns_or_safe_ranges(steps, seed):
    rec = BanditRecommender(EAGER, np.random.default_rng(seed))
    issues, nudges = _run_stream(rec, steps, EAGER)
    _replay_info(issues, EAGER)
    _check_nudges(nudges, EAGER)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow], phases=NO_SHRINK)
@given(steps=st.lists(step_st, min_size=20, max_size=80), seed=st.integers(0, 2**16))
def test_heuristic_policy_never_violates_budgets_cooldowns_or_safe_ranges(steps, seed):
    cfg = dataclasses.replace(CONFIG, heuristic=dataclasses.replace(CONFIG.heuristic, exploration=0.3))
    pol = HeuristicPolicy(cfg, np.random.default_rng(seed))
    issues, nudges = _run_stream(pol, steps, cfg)
    _replay_info(issues, cfg)
    _check_nudges(nudges, cfg)


class _Greedy:
    """Wants a cue every time: the first feasible one (stress test of the ledger)."""

    name = "greedy"

    def choose(self, phase, features, snapshot, cues, feasible, score):
        i = int(np.flatnonzero(feasible)[0])
        p = np.zeros(len(cues))
        p[i] = 1.0
        return i, p, 0.0, {}

    def learn(self, phase, cue, x, reward):
        pass


@settings(max_examples=30, deadline=None)
@given(dts=st.lists(st.floats(0.01, 2.0), min_size=10, max_size=120),
       phases=st.lists(st.sampled_from(["approach", "align", "insert", "transport"]), min_size=10, max_size=120))
def test_ledger_holds_against_a_greedy_chooser(dts, phases):
    ch = InfoChannel(CONFIG, _Greedy(), CATALOGUE)
    t, issues = 0.0, []
    base = dict(dt=0.1, dist=0.1, speed=0.2, force=10.0, torque=1.0, effort=1.0, margin=0.5, conf=0.9,
                admissible=True, subopt=0.1, events=[], nan=None, engaged=True)
    for dt, ph in zip(dts, phases):
        t = round(t + dt, 6)
        out = ch.step(_snapshot(t, {**base, "phase": ph}))
        if out.issued is not None:
            issues.append((t, ph, out.issued))
            assert out.issued in out.cues
        # what is shown never exceeds the phase's C_max
        assert sum(CATALOGUE[c].total_cost for c in out.cues) <= CONFIG.info.phases[ph].c_max + 1e-9 or out.issued is None
    _replay_info(issues, CONFIG)
    assert issues, "a greedy chooser must have issued something"


def test_snapshot_budgets_and_cooldowns_from_the_nudge_manager_are_respected():
    rec = BanditRecommender(EAGER, np.random.default_rng(0))
    base = dict(dt=0.5, phase="approach", dist=0.3, speed=0.45, force=30.0, torque=3.0, effort=1.0, margin=0.1,
                conf=0.95, admissible=False, subopt=0.4, events=[], nan=None, engaged=True)
    t = 0.0
    for _ in range(40):
        t += 0.5
        snap = dataclasses.replace(_snapshot(t, base), budgets={"visual": 0.0, "audio": 0.0},
                                   cooldowns={"guidance_scale": 5.0, "workspace_scale": 5.0,
                                              "haptic_resistance_scale": 5.0})
        n = rec.decide(snap)
        assert not n.cues
        assert n.assist == rec.base  # every group is in the manager's cool-down: hold
        rej = n.diagnostics["info"]["rejected"]
        assert all(any("snapshot budget" in r for r in reasons) for reasons in rej.values())


def test_reward_windows_of_the_same_cue_close_one_at_a_time():
    """With a repeat cool-down shorter than the reward window two windows of one cue can be
    open at once; closing the older leaves the newer pending (scored later, in issue order)."""
    from teleonudge.bandit.heuristic import HeuristicInfoChooser
    from teleonudge.bandit.info import _Pending

    cfg = BanditConfig.load()
    ch = InfoChannel(cfg, HeuristicInfoChooser(cfg, np.random.default_rng(0)), CATALOGUE)
    phase, spec = next(iter(cfg.info.phases.items()))
    cue = spec.cues[0]
    d = len(cfg.info.features)
    K = len(spec.cues)

    def pending(t0, fill):
        return _Pending(phase, cue, 0, np.full(d, fill), t0, (True,) * K, np.full(K, 1.0 / K), 0.0, 0.0, {}, {})

    first, second = pending(0.0, 0.25), pending(1.0, 0.5)
    ch.pending = [first, second]
    window = cfg.info.reward.window
    recs = ch._close_due(window + 0.5)  # the first window is over, the second is not
    assert [r.t for r in recs] == [0.0] and ch.pending == [second]
    recs = ch._close_due(1.0 + window)
    assert [r.t for r in recs] == [1.0] and ch.pending == []
