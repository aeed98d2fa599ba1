"""Trial protocols of thesis 5.3 as seeded, printable schedules.

:func:`make_schedule` draws, for N participants, the order of the two tasks (randomised per
participant), the gearbox trials (each mode ``repetitions`` times) and the insertion trials
(each mode with each peg), with the mode order randomised under the constraint that no mode
comes twice in a row within a task, preceded by a training trial. Every trial gets its own seed
derived from the study seed and its position (``numpy.random.SeedSequence``), so a trial's
randomness does not depend on which executor runs it or in which order.

:func:`validate_schedule` checks a schedule (drawn here or edited by hand and read back with
:meth:`Schedule.from_csv`) against the protocol and lists every violation.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from teleonudge.models.config import ConfigError, ParameterError, build, load_toml, require_positive

from .modes import MODE_NAMES

__all__ = [
    "TrainingConfig",
    "GearboxProtocol",
    "InsertionProtocol",
    "ProtocolConfig",
    "TrialSpec",
    "Schedule",
    "make_schedule",
    "validate_schedule",
    "no_repeat_order",
    "trial_seed",
    "trial_seeds",
]

TASKS = ("gearbox", "insertion")


@dataclasses.dataclass(frozen=True)
class TrainingConfig:
    enabled: bool = True
    mode: str = "full"
    duration: float = 120.0  # [s]

    def __post_init__(self) -> None:
        require_positive("training.duration", self.duration)


@dataclasses.dataclass(frozen=True)
class GearboxProtocol:
    repetitions: int = 2
    time_limit: float = 300.0  # [s]
    warning_before: float = 30.0  # [s]

    def __post_init__(self) -> None:
        if isinstance(self.repetitions, bool) or self.repetitions < 1:
            raise ParameterError(f"gearbox.repetitions must be an integer >= 1, got {self.repetitions!r}")
        require_positive("gearbox.time_limit", self.time_limit)
        if not 0.0 <= self.warning_before < self.time_limit:
            raise ParameterError(f"gearbox.warning_before = {self.warning_before} must be in [0, time_limit)")


@dataclasses.dataclass(frozen=True)
class InsertionProtocol:
    pegs: tuple[str, ...] = ("peg_small", "peg_medium", "peg_large")
    time_limit: float = 180.0  # [s]
    warning_before: float = 30.0  # [s]

    def __post_init__(self) -> None:
        if not self.pegs or len(set(self.pegs)) != len(self.pegs):
            raise ParameterError(f"insertion.pegs must be distinct names, got {list(self.pegs)}")
        require_positive("insertion.time_limit", self.time_limit)
        if not 0.0 <= self.warning_before < self.time_limit:
            raise ParameterError(f"insertion.warning_before = {self.warning_before} must be in [0, time_limit)")


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
    """The protocol (thesis 5.3), from ``configs/studies/protocol.toml``."""

    participants: int = 10
    tasks: tuple[str, ...] = TASKS
    randomize_task_order: bool = True
    modes: tuple[str, ...] = MODE_NAMES
    no_repeat: bool = True
    training: TrainingConfig = TrainingConfig()
    gearbox: GearboxProtocol = GearboxProtocol()
    insertion: InsertionProtocol = InsertionProtocol()

    def __post_init__(self) -> None:
        if isinstance(self.participants, bool) or not isinstance(self.participants, int) or self.participants < 1:
            raise ParameterError(f"participants must be an integer >= 1, got {self.participants!r}")
        bad = [t for t in self.tasks if t not in TASKS]
        if bad or not self.tasks or len(set(self.tasks)) != len(self.tasks):
            raise ParameterError(f"tasks = {list(self.tasks)} must be distinct names from {list(TASKS)}")
        if not self.modes or len(set(self.modes)) != len(self.modes):
            raise ParameterError(f"modes must be distinct, got {list(self.modes)}")
        if self.no_repeat and len(self.modes) < 2 and (self.gearbox.repetitions > 1 or len(self.insertion.pegs) > 1):
            raise ParameterError("no_repeat needs at least two modes when a mode occurs more than once per task")

    @classmethod
    def load(cls, source: str | Path = "studies/protocol") -> ProtocolConfig:
        return build(cls, load_toml(source), str(source))

    def time_limit(self, task: str) -> float:
        return {"gearbox": self.gearbox.time_limit, "insertion": self.insertion.time_limit}.get(task, self.training.duration)

    def trials_per_task(self, task: str) -> int:
        return len(self.modes) * (self.gearbox.repetitions if task == "gearbox" else len(self.insertion.pegs))


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    """One scheduled trial."""

    participant: str
    index: int  # running number within the participant's session (the training trial is 0)
    task: str  # "gearbox", "insertion" or "training"
    mode: str
    time_limit: float  # [s]; exceeding it is a failure (the training duration for training)
    seed: int  # this trial's own seed
    repetition: int = 0  # gearbox: 1..repetitions; insertion: 1..len(pegs) (per mode)
    peg: str = ""  # insertion only
    training: bool = False
    task_trial: int = 0  # number of the trial within its task (1-based; 0 for training)

    @property
    def trial_id(self) -> str:
        tail = f"-{self.peg}" if self.peg else (f"-r{self.repetition}" if self.task == "gearbox" else "")
        return f"{self.participant}-{self.index:02d}-{self.task}-{self.mode}{tail}"

    def as_row(self) -> dict:
        return dataclasses.asdict(self)


_CSV_FIELDS = tuple(f.name for f in dataclasses.fields(TrialSpec))


def trial_seeds(study_seed: int, participant_number: int, count: int) -> list[int]:
    """63-bit seeds of trials 0..count-1 of participant number ``participant_number``: the
    ``SeedSequence(study_seed, spawn_key=(participant_number,))`` state words, so a trial's
    seed depends only on the study seed and its position."""
    ss = np.random.SeedSequence(entropy=int(study_seed), spawn_key=(int(participant_number),))
    return [int(w >> np.uint64(1)) for w in ss.generate_state(max(1, int(count)), dtype=np.uint64)]


def trial_seed(study_seed: int, participant_number: int, index: int) -> int:
    """The seed of trial ``index`` of participant number ``participant_number``."""
    return trial_seeds(study_seed, participant_number, index + 1)[index]


def no_repeat_order(counts: Sequence[tuple[str, int]], rng: np.random.Generator) -> list[str]:
    """A random sequence with each item ``counts[i][0]`` repeated ``counts[i][1]`` times and no
    item twice in a row: at every position the next item is drawn with probability
    proportional to its remaining count among those that keep the rest arrangeable (with ``c``
    just used and N positions left, ``c`` fits at most floor(N/2) of them, any other item at
    most ceil(N/2)). Raises if the counts admit no such sequence."""
    left = {k: int(n) for k, n in counts if n > 0}
    total = sum(left.values())
    if left and max(left.values()) > (total + 1) // 2:
        raise ParameterError(f"no arrangement without repeats exists for counts {dict(counts)}")
    out: list[str] = []
    last: str | None = None
    keys = [k for k, _ in counts]
    while total:
        options, weights = [], []
        rest = total - 1
        ranked = sorted(left.values(), reverse=True)
        for k in keys:
            n = left.get(k, 0)
            if n == 0 or k == last:
                continue
            # the largest count among the other items after k is taken
            other = ranked[1] if n == ranked[0] and ranked.count(n) == 1 and len(ranked) > 1 else ranked[0]
            if n == ranked[0] and ranked.count(n) == 1 and len(ranked) == 1:
                other = 0
            ok = n - 1 <= rest // 2 and other <= (rest + 1) // 2
            if ok:
                options.append(k)
                weights.append(n)
        if not options:  # pragma: no cover - excluded by the feasibility rule
            raise ParameterError(f"no-repeat arrangement failed at {out}")
        u = rng.random() * sum(weights)
        pick, acc = len(options) - 1, 0.0
        for i, w in enumerate(weights):
            acc += w
            if u < acc:
                pick = i
                break
        k = options[pick]
        out.append(k)
        left[k] -= 1
        total -= 1
        last = k
    return out


@dataclasses.dataclass(frozen=True)
class Schedule:
    """A drawn protocol: every trial of every participant, in the order they are run."""

    protocol: ProtocolConfig
    seed: int
    participants: tuple[str, ...]
    trials: tuple[TrialSpec, ...]

    def for_participant(self, participant: str) -> tuple[TrialSpec, ...]:
        return tuple(t for t in self.trials if t.participant == participant)

    def task_order(self, participant: str) -> tuple[str, ...]:
        order: list[str] = []
        for t in self.for_participant(participant):
            if not t.training and t.task not in order:
                order.append(t.task)
        return tuple(order)

    def to_csv(self, path: str | Path | None = None) -> str:
        """The schedule as CSV (one row per trial); written to ``path`` if given."""
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=_CSV_FIELDS, lineterminator="\n")
        w.writeheader()
        for t in self.trials:
            w.writerow(t.as_row())
        text = buf.getvalue()
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_csv(cls, source: str | Path, protocol: ProtocolConfig, seed: int = 0) -> Schedule:
        """Read a schedule CSV (as written by :meth:`to_csv`, possibly edited by hand)."""
        text = str(source) if "\n" in str(source) else Path(source).read_text()
        rows = list(csv.DictReader(io.StringIO(text)))
        if not rows:
            raise ConfigError("schedule CSV has no rows")
        missing = [f for f in _CSV_FIELDS if f not in rows[0]]
        if missing:
            raise ConfigError(f"schedule CSV lacks column(s) {missing}")
        trials = []
        for i, r in enumerate(rows, start=2):
            try:
                trials.append(TrialSpec(
                    participant=r["participant"], index=int(r["index"]), task=r["task"], mode=r["mode"],
                    time_limit=float(r["time_limit"]), seed=int(r["seed"]), repetition=int(r["repetition"]),
                    peg=r["peg"], training=r["training"] in ("True", "true", "1"), task_trial=int(r["task_trial"])))
            except (KeyError, ValueError) as exc:
                raise ConfigError(f"schedule CSV line {i}: {exc}") from exc
        participants = tuple(dict.fromkeys(t.participant for t in trials))
        return cls(protocol=protocol, seed=seed, participants=participants, trials=tuple(trials))

    def to_text(self) -> str:
        """A printable schedule: per participant, the numbered trials a lab runs."""
        labels = {"gearbox": "Gearbox", "insertion": "Insertion", "training": "Training"}
        lines = [f"Study schedule (seed {self.seed}): {len(self.participants)} participants, "
                 f"{len(self.trials)} trials"]
        for p in self.participants:
            lines.append("")
            lines.append(f"Participant {p} — task order: {' then '.join(self.task_order(p))}")
            lines.append(f"  {'#':>3}  {'task':<10} {'mode':<14} {'detail':<12} {'limit':>6}")
            for t in self.for_participant(p):
                detail = t.peg if t.peg else (f"rep {t.repetition}" if t.task == "gearbox" else "explore")
                lines.append(f"  {t.index:>3}  {labels[t.task]:<10} {t.mode:<14} {detail:<12} {t.time_limit:>5.0f}s")
        return "\n".join(lines) + "\n"


def make_schedule(protocol: ProtocolConfig, seed: int, participants: Sequence[str] | None = None) -> Schedule:
    """Draw the schedule of ``protocol`` with ``seed`` (see the module docstring).
    ``participants`` are the ids (default ``P01..PNN``)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParameterError(f"seed must be a non-negative integer, got {seed!r}")
    n = protocol.participants
    width = max(2, len(str(n)))
    ids = tuple(participants) if participants is not None else tuple(f"P{i + 1:0{width}d}" for i in range(n))
    if len(ids) != n or len(set(ids)) != n:
        raise ParameterError(f"need {n} distinct participant ids, got {list(ids)}")
    rng = np.random.default_rng(np.random.SeedSequence(entropy=int(seed), spawn_key=(0xC0DE,)))
    trials: list[TrialSpec] = []
    n_trials = 1 + sum(protocol.trials_per_task(t) for t in protocol.tasks)
    for pnum, pid in enumerate(ids):
        seeds = trial_seeds(seed, pnum, n_trials)
        tasks = list(protocol.tasks)
        if protocol.randomize_task_order and len(tasks) > 1:
            tasks = [tasks[i] for i in rng.permutation(len(tasks))]
        index = 0
        if protocol.training.enabled:
            trials.append(TrialSpec(pid, 0, "training", protocol.training.mode, protocol.training.duration,
                                    seeds[0], training=True))
        index = 1
        for task in tasks:
            if task == "gearbox":
                per = protocol.gearbox.repetitions
                modes = _order(protocol, per, rng)
                seen: Counter[str] = Counter()
                for k, mode in enumerate(modes, start=1):
                    seen[mode] += 1
                    trials.append(TrialSpec(pid, index, task, mode, protocol.gearbox.time_limit,
                                            seeds[index], repetition=seen[mode], task_trial=k))
                    index += 1
            else:
                pegs = protocol.insertion.pegs
                modes = _order(protocol, len(pegs), rng)
                peg_order = {m: [pegs[i] for i in rng.permutation(len(pegs))] for m in protocol.modes}
                seen = Counter()
                for k, mode in enumerate(modes, start=1):
                    peg = peg_order[mode][seen[mode]]
                    seen[mode] += 1
                    trials.append(TrialSpec(pid, index, task, mode, protocol.insertion.time_limit,
                                            seeds[index], repetition=seen[mode], peg=peg,
                                            task_trial=k))
                    index += 1
    return Schedule(protocol=protocol, seed=int(seed), participants=ids, trials=tuple(trials))


def _order(protocol: ProtocolConfig, per_mode: int, rng: np.random.Generator) -> list[str]:
    counts = [(m, per_mode) for m in protocol.modes]
    if protocol.no_repeat:
        return no_repeat_order(counts, rng)
    items = [m for m in protocol.modes for _ in range(per_mode)]
    return [items[i] for i in rng.permutation(len(items))]


def validate_schedule(schedule: Schedule) -> list[str]:
    """Every way ``schedule`` breaks its protocol (empty if it meets it): trial counts per
    task and mode, each peg once per mode, no mode twice in a row within a task, the training
    trial first, running indices, time limits, distinct trial seeds."""
    p = schedule.protocol
    problems: list[str] = []
    seeds = Counter(t.seed for t in schedule.trials)
    dup = [s for s, c in seeds.items() if c > 1]
    if dup:
        problems.append(f"{len(dup)} trial seed(s) used more than once")
    for pid in schedule.participants:
        trials = schedule.for_participant(pid)
        idx = [t.index for t in trials]
        start = 0 if p.training.enabled else 1
        if idx != list(range(start, start + len(trials))):
            problems.append(f"{pid}: trial indices {idx} are not consecutive from {start}")
        training = [t for t in trials if t.training]
        if p.training.enabled:
            if len(training) != 1 or not trials or not trials[0].training:
                problems.append(f"{pid}: needs exactly one training trial, first")
        elif training:
            problems.append(f"{pid}: has a training trial but training is disabled")
        order = schedule.task_order(pid)
        if sorted(order) != sorted(p.tasks):
            problems.append(f"{pid}: tasks {list(order)} differ from {list(p.tasks)}")
        for task in p.tasks:
            pos = [i for i, t in enumerate(trials) if t.task == task and not t.training]
            seq = [trials[i] for i in pos]
            # the task's trials are one block
            if pos and pos != list(range(pos[0], pos[0] + len(pos))):
                problems.append(f"{pid} {task}: trials are not one consecutive block")
            if len(seq) != p.trials_per_task(task):
                problems.append(f"{pid} {task}: {len(seq)} trials, expected {p.trials_per_task(task)}")
            counts = Counter(t.mode for t in seq)
            per = p.gearbox.repetitions if task == "gearbox" else len(p.insertion.pegs)
            for m in p.modes:
                if counts.get(m, 0) != per:
                    problems.append(f"{pid} {task}: mode {m} occurs {counts.get(m, 0)} times, expected {per}")
            extra = sorted(set(counts) - set(p.modes))
            if extra:
                problems.append(f"{pid} {task}: unknown mode(s) {extra}")
            if p.no_repeat:
                for a, b in zip(seq, seq[1:]):
                    if a.mode == b.mode:
                        problems.append(f"{pid} {task}: mode {a.mode} twice in a row (trials {a.index}, {b.index})")
            if task == "insertion":
                for m in p.modes:
                    pegs = sorted(t.peg for t in seq if t.mode == m)
                    if pegs != sorted(p.insertion.pegs):
                        problems.append(f"{pid} insertion: mode {m} has pegs {pegs}, expected each of {sorted(p.insertion.pegs)} once")
            limit = p.time_limit(task)
            bad = [t.index for t in seq if t.time_limit != limit]
            if bad:
                problems.append(f"{pid} {task}: trials {bad} have a time limit other than {limit} s")
            ks = [t.task_trial for t in seq]
            if ks != list(range(1, len(seq) + 1)):
                problems.append(f"{pid} {task}: task_trial numbers {ks} are not 1..{len(seq)}")
    return problems
