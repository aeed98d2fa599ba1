"""Feedback modes (5.2) and simulated participants (2.3.2, 4.2)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from teleonudge.follower.operator import OperatorParams
from teleonudge.models.config import ConfigError, ParameterError
from teleonudge.models.params import TeleopParams
from teleonudge.models.tasks import load_task
from teleonudge.models.vocabulary import AssistParams, Cue, Nudge, TaskSnapshot
from teleonudge.studies.modes import MODE_NAMES, ModeGate, load_modes, mode_teleop_params
from teleonudge.studies.participants import (
    ParticipantTraits,
    PopulationConfig,
    WorkloadConfig,
    choose_part,
    draw_participants,
    load_population,
    model_matched,
    perceive_assist,
    random_admissible_order,
    trial_condition,
)

MODES = load_modes()
GEAR = load_task("gearbox")
INPUTS = GEAR.planner_inputs()


def test_six_modes_as_in_thesis_5_2():
    assert MODES.names == MODE_NAMES
    m = {x.name: x for x in MODES}
    assert not (m["manual"].coupling_rendering or m["manual"].contact_rendering or m["manual"].audio or m["manual"].indicators)
    assert m["base"].contact_rendering and m["base"].audio and not m["base"].uses_recommender and not m["base"].manual_adjustment
    assert m["enhanced_base"].indicators and m["enhanced_base"].manual_adjustment and not m["enhanced_base"].uses_recommender
    assert m["pure_info"].info_channel and not m["pure_info"].dynamic_channel and not m["pure_info"].insertion_helper
    assert m["pure_dynamics"].dynamic_channel and m["pure_dynamics"].insertion_helper and not m["pure_dynamics"].info_channel
    assert m["full"].info_channel and m["full"].dynamic_channel and m["full"].insertion_helper
    for name in ("pure_info", "pure_dynamics", "full"):  # build on the enhanced baseline
        assert set(m["enhanced_base"].indicators) <= set(m[name].indicators) and m[name].manual_adjustment


def test_mode_rendering_changes_the_model():
    base = TeleopParams.from_config()
    manual = mode_teleop_params(MODES["manual"], base, MODES.rendering)
    assert manual.coupling.stiffness == 0.0 and manual.contact.feedback_gain == 0.0
    full = mode_teleop_params(MODES["full"], base, MODES.rendering)
    assert full.coupling == base.coupling and full.contact.feedback_gain == MODES.rendering.contact_gain > 0


class _Fixed:
    """A recommender that always proposes strong guidance and two cues (one audio-only)."""

    def __init__(self):
        self.observed = []

    def decide(self, snapshot):
        return Nudge(assist=AssistParams(guidance_scale=1.5, workspace_scale=2.0), cues=frozenset({Cue.distance, Cue.clutch}),
                     start_time=snapshot.t, duration=0.5, source="fixed")

    def observe(self, outcome):
        self.observed.append(outcome)


def _snap(phase="align", task="insertion"):
    return TaskSnapshot(t=1.0, task=task, phase=phase, ee_position=[0.3, 0.4, 0.1])


@pytest.mark.parametrize("name", MODE_NAMES)
def test_mode_gate_passes_only_what_the_mode_allows(name):
    mode = MODES[name]
    fixed = AssistParams.base()
    inner = _Fixed() if mode.uses_recommender else None
    gate = ModeGate(mode, inner, fixed, MODES.helper)
    n = gate.decide(_snap())
    if mode.dynamic_channel:
        assert n.assist.guidance_scale == 1.5 and n.assist.workspace_scale == 2.0
    else:
        assert (n.assist.guidance_scale, n.assist.workspace_scale) == (fixed.guidance_scale, fixed.workspace_scale)
    assert n.cues == (frozenset({Cue.distance, Cue.clutch}) if mode.info_channel else frozenset())
    helper = MODES.helper.gain if mode.insertion_helper else 0.0
    assert n.assist.insertion_helper_gain == helper
    assert gate.decide(_snap(phase="approach")).assist.insertion_helper_gain == 0.0  # not a helper phase
    assert gate.decide(_snap(task="gearbox")).assist.insertion_helper_gain == 0.0
    if mode.uses_recommender and not mode.dynamic_channel:
        assert "assist" in n.diagnostics["removed_by_mode"]


def test_mode_gate_refuses_a_missing_recommender():
    with pytest.raises(ParameterError, match="needs a recommender"):
        ModeGate(MODES["full"], None, AssistParams.base())


def test_mode_config_errors(tmp_path):
    p = tmp_path / "modes.toml"
    p.write_text('order = ["x"]\n[modes.x]\nlabel = "X"\ncoupling_rendering = false\ncontact_rendering = true\naudio = false\n')
    with pytest.raises(ParameterError, match="contact_rendering needs coupling_rendering"):
        load_modes(p)
    p.write_text('order = ["x"]\n[modes.x]\nlabel = "X"\ncoupling_rendering = true\ncontact_rendering = true\naudio = false\n'
                 'indicators = ["bogus"]\n')
    with pytest.raises(ParameterError, match="bogus"):
        load_modes(p)
    with pytest.raises(ParameterError, match="unknown feedback mode"):
        MODES["turbo"]


# --------------------------------------------------------------------------------------------
# participants
# --------------------------------------------------------------------------------------------


def test_model_matched_is_the_followers_model():
    m = model_matched("M")
    op = OperatorParams()
    assert (m.reaction_delay, m.motor_noise_std, m.motor_noise_fraction, m.max_force) == (
        op.reaction_delay, op.motor_noise_std, op.motor_noise_fraction, op.max_force)
    assert (m.attention, m.compliance, m.planner_adherence, m.perception_noise_scale, m.parameter_reaction_gain) == (1, 1, 1, 1, 1)
    assert (m.slip_probability, m.parameter_change_threshold, m.learning, m.fatigue) == (0, 0, 0, 0)
    cond = trial_condition(m, 20, 0.01)
    assert cond.operator == OperatorParams() and cond.slip_probability == 0.0


def test_draws_are_seeded_and_mismatch_scales_the_same_people():
    pop = load_population().population
    kw = dict(gearbox_parts=INPUTS.parts, predecessors=INPUTS.predecessors, planner_order=("shaft_large",))
    a = draw_participants(5, np.random.default_rng(3), pop, **kw)
    b = draw_participants(5, np.random.default_rng(3), pop, **kw)
    assert a == b and len({p.participant_id for p in a}) == 5
    zero = draw_participants(5, np.random.default_rng(3), pop, mismatch=0.0, **kw)
    for p in zero:
        assert dataclasses.replace(p, habitual_order=()) == dataclasses.replace(model_matched(p.participant_id), habitual_order=())
    half = draw_participants(5, np.random.default_rng(3), pop, mismatch=0.5, **kw)
    two = draw_participants(5, np.random.default_rng(3), pop, mismatch=2.0, **kw)
    for p0, p5, p1, p2 in zip(zero, half, a, two):
        # additive traits grow linearly with the level (same deviations drawn at every level)
        d5, d1, d2 = (p.motor_noise_std - p0.motor_noise_std for p in (p5, p1, p2))
        assert d5 == pytest.approx(0.5 * d1) and d2 == pytest.approx(2.0 * d1)
        # multiplicative ones log-linearly
        assert math.log(p2.perception_noise_scale) == pytest.approx(2.0 * math.log(p1.perception_noise_scale))
        assert p2.attention <= p1.attention <= p5.attention <= 1.0
    for p in a:  # habits are admissible orders
        placed: set[str] = set()
        for part in p.habitual_order:
            assert INPUTS.predecessors[part] <= placed
            placed.add(part)


def test_perceiving_parameter_changes():
    """4.2: small changes go unnoticed, noticed ones are over- or under-estimated."""
    base = AssistParams.base()
    matched = model_matched()
    new = base.replace(guidance_scale=0.5)
    assert perceive_assist(base, base, new, matched) == new
    dull = dataclasses.replace(matched, parameter_change_threshold=0.3)  # 0.3 of s_g's range [0, 2] = 0.6
    assert perceive_assist(base, base, new, dull).guidance_scale == 0.0
    big = base.replace(guidance_scale=1.0)
    assert perceive_assist(base, base, big, dull).guidance_scale == 1.0
    over = dataclasses.replace(matched, parameter_reaction_gain=1.5)
    assert perceive_assist(base, base, new, over).guidance_scale == pytest.approx(0.75)
    assert perceive_assist(base, base, base.replace(guidance_scale=1.8), over).guidance_scale == 2.0  # clamped


def test_part_choice_frequencies():
    rng = np.random.default_rng(0)
    traits = dataclasses.replace(model_matched(), planner_adherence=0.3, habitual_order=("b", "a", "c"))
    picks = [choose_part(["a", "b", "c"], frozenset({"a", "b"}), "a", traits, 0.2, rng) for _ in range(20000)]
    why = {w: sum(1 for _, x in picks if x == w) / len(picks) for w in ("slip", "planner", "habit")}
    # P(slip) = 0.2, P(planner) = 0.8 * 0.3 = 0.24, P(habit) = 0.56; binomial sd at n = 20000 is
    # < 0.0036, so 0.015 is > 4 sd
    assert why["slip"] == pytest.approx(0.2, abs=0.015)
    assert why["planner"] == pytest.approx(0.24, abs=0.015)
    assert all(p == "b" for p, w in picks if w == "habit")
    assert sum(1 for p, w in picks if w == "slip" and p == "c") / len(picks) == pytest.approx(0.2 / 3, abs=0.01)


def test_learning_and_fatigue_follow_their_formulas():
    t = dataclasses.replace(model_matched(), motor_noise_std=0.8, reaction_delay=0.2, slip_probability=0.3,
                            learning=0.5, fatigue=0.02)
    tau = load_population().learning.time_constant_trials
    for k in (0, 5, 30):
        c = trial_condition(t, k, 0.01)
        keep = 1 - 0.5 * (1 - math.exp(-k / tau))
        assert c.operator.motor_noise_std == pytest.approx((0.2 + keep * 0.6) * (1 + 0.02 * k))
        assert c.slip_probability == pytest.approx(keep * 0.3)
        assert c.operator.reaction_delay == pytest.approx(round(keep * 0.2 / 0.01) * 0.01)


def test_random_admissible_orders_and_errors():
    rng = np.random.default_rng(1)
    import itertools

    orders = {random_admissible_order(INPUTS.parts, INPUTS.predecessors, rng) for _ in range(300)}
    linear_extensions = {o for o in itertools.permutations(INPUTS.parts)
                         if all(INPUTS.predecessors[p] <= set(o[:i]) for i, p in enumerate(o))}
    assert orders == linear_extensions  # every admissible order is drawn (3 for the gearbox), nothing else
    with pytest.raises(ParameterError, match="no admissible part"):
        random_admissible_order(["a", "b"], {"a": frozenset({"b"}), "b": frozenset({"a"})}, rng)
    with pytest.raises(ParameterError, match="attention"):
        ParticipantTraits("P", attention=1.5)
    with pytest.raises(ParameterError, match="sum to 1"):
        WorkloadConfig(w_effort=0.9)
    with pytest.raises(ConfigError, match="unknown section"):
        p = __import__("pathlib").Path(__import__("tempfile").mkdtemp()) / "pop.toml"
        p.write_text("[people]\nn = 3\n")
        load_population(p)
    with pytest.raises(ParameterError, match="mismatch"):
        draw_participants(2, rng, PopulationConfig(), mismatch=-1.0)
