"""Protocols (thesis 5.3): seeded, printable schedules that meet the constraints."""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np
import pytest

from teleonudge.models.config import ConfigError, ParameterError
from teleonudge.studies.protocol import (
    ProtocolConfig,
    Schedule,
    make_schedule,
    no_repeat_order,
    trial_seed,
    validate_schedule,
)

THESIS = ProtocolConfig.load()


def test_packaged_protocol_is_the_thesis_protocol():
    p = THESIS
    assert p.participants == 10 and set(p.tasks) == {"gearbox", "insertion"} and p.randomize_task_order
    assert p.modes == ("manual", "base", "enhanced_base", "pure_info", "pure_dynamics", "full")
    assert p.trials_per_task("gearbox") == 12 and p.trials_per_task("insertion") == 18
    assert p.gearbox.time_limit == 300.0 and p.insertion.time_limit == 180.0 and p.training.enabled


def test_schedules_meet_the_constraints_for_1000_seeds():
    """Counts (12 gearbox, 18 insertion per participant), each mode x peg once, no mode twice in
    a row, a training trial first, consecutive task blocks, distinct seeds — for 1000 seeds; and
    the task order is randomised (both orders occur, about half each over participants)."""
    first_task = Counter()
    first_mode = Counter()
    modes = set(THESIS.modes)
    for seed in range(1000):
        s = make_schedule(THESIS, seed)
        problems = validate_schedule(s)
        assert not problems, f"seed {seed}: {problems[:3]}"
        assert len(s.trials) == 10 * 31
        # the constraints checked directly as well (not only through validate_schedule)
        for p in s.participants:
            trials = s.for_participant(p)
            assert trials[0].training and not any(t.training for t in trials[1:])
            tasks = [t.task for t in trials[1:]]
            first_task[tasks[0]] += 1
            assert tasks == [tasks[0]] * len([t for t in tasks if t == tasks[0]]) + \
                [tasks[-1]] * len([t for t in tasks if t == tasks[-1]])  # two blocks
            gear = [t for t in trials if t.task == "gearbox"]
            ins = [t for t in trials if t.task == "insertion"]
            assert Counter(t.mode for t in gear) == {m: 2 for m in modes}
            assert Counter((t.mode, t.peg) for t in ins) == {(m, g): 1 for m in modes for g in THESIS.insertion.pegs}
            for block in (gear, ins):
                assert all(a.mode != b.mode for a, b in zip(block, block[1:]))
                assert {t.time_limit for t in block} == {300.0 if block is gear else 180.0}
            first_mode[gear[0].mode] += 1
    # 10000 participants: the count of gearbox-first is Binomial(10000, 1/2): 5000 +- 50 (1 sd);
    # 5 sd = 250 keeps a correct implementation from failing by chance
    assert abs(first_task["gearbox"] - 5000) < 250
    # the mode order is randomised: each mode opens the gearbox block ~1/6 of the time
    # (Binomial(10000, 1/6): 1667 +- 37; 5 sd = 186)
    assert set(first_mode) == modes and all(abs(c - 10000 / 6) < 186 for c in first_mode.values()), first_mode


def test_same_seed_same_schedule_and_seeds_depend_on_position_only():
    a, b, c = make_schedule(THESIS, 7), make_schedule(THESIS, 7), make_schedule(THESIS, 8)
    assert a == b and a.trials != c.trials
    assert [t.seed for t in a.trials][:3] == [trial_seed(7, 0, i) for i in range(3)]
    # a different number of participants does not change the first participant's trial seeds
    small = make_schedule(dataclasses.replace(THESIS, participants=2), 7)
    assert [t.seed for t in small.for_participant("P01")] == [t.seed for t in a.for_participant("P01")]


def test_printable_schedule_and_csv_round_trip(tmp_path):
    s = make_schedule(THESIS, 3)
    text = s.to_text()
    assert "Participant P01" in text and "peg_small" in text and "rep 2" in text and text.count("Training") == 10
    path = tmp_path / "schedule.csv"
    s.to_csv(path)
    back = Schedule.from_csv(path, THESIS, 3)
    assert back.trials == s.trials and not validate_schedule(back)


def test_validation_finds_hand_made_violations(tmp_path):
    s = make_schedule(THESIS, 1)
    rows = s.to_csv().splitlines()
    # give P01's second gearbox trial the mode of its first: a repeat and wrong counts
    trials = list(s.trials)
    g = [i for i, t in enumerate(trials) if t.participant == "P01" and t.task == "gearbox"]
    trials[g[1]] = dataclasses.replace(trials[g[1]], mode=trials[g[0]].mode)
    broken = dataclasses.replace(s, trials=tuple(trials))
    problems = validate_schedule(broken)
    assert any("twice in a row" in p for p in problems) and any("occurs 3 times" in p for p in problems)
    dropped = dataclasses.replace(s, trials=tuple(t for t in s.trials if not (t.participant == "P02" and t.peg == "peg_large" and t.mode == "full")))
    problems = validate_schedule(dropped)
    assert any("P02 insertion" in p and "full" in p for p in problems)
    assert rows[0].startswith("participant,index,task,mode")


def test_no_repeat_order_is_random_and_refuses_impossible_counts():
    rng = np.random.default_rng(0)
    seqs = {tuple(no_repeat_order([("a", 2), ("b", 2), ("c", 2)], rng)) for _ in range(200)}
    assert len(seqs) > 20  # many different arrangements
    for seq in seqs:
        assert all(x != y for x, y in zip(seq, seq[1:])) and Counter(seq) == {"a": 2, "b": 2, "c": 2}
    assert no_repeat_order([("a", 2), ("b", 1)], rng) == ["a", "b", "a"]  # the only arrangement
    with pytest.raises(ParameterError, match="no arrangement without repeats"):
        no_repeat_order([("a", 3), ("b", 1)], rng)


def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ParameterError, match="gearbox.repetitions"):
        ProtocolConfig(gearbox=dataclasses.replace(THESIS.gearbox, repetitions=0))
    with pytest.raises(ParameterError, match="tasks"):
        ProtocolConfig(tasks=("gearbox", "juggling"))
    bad = tmp_path / "p.toml"
    bad.write_text("participants = 3\nshuffle = true\n")
    with pytest.raises(ConfigError, match="shuffle"):
        ProtocolConfig.load(bad)
    with pytest.raises(ParameterError, match="seed"):
        make_schedule(THESIS, -1)
