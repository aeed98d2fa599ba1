"""A simulated user study (thesis 5, 6): participants, the protocol's schedule, the trials of
every arm (recommender) at model level — and a plant-level sample — then the analysis.

Arms and shared trials: each arm is one recommender (e.g. the bandit and the Stackelberg
leader). A trial in a mode with a recommender channel is run once per arm; a trial in a mode
without one (manual, base, enhanced base) does not depend on the recommender, so it is run once
(arm ``shared``) and counts for every arm in the analysis. Every arm sees the same participants,
schedule and trial seeds (common random numbers), so arm differences are paired.

Layout of a study directory::

    study.json          the configuration, seed and package versions
    schedule.csv/.txt   the protocol's schedule (printable)
    participants.json   every participant's traits
    logs/<arm>/<participant>/<trial>/   arm.csv haptic.csv head.csv recommender.jsonl summary.json
    results/<arm>/<trial>.json          one per finished trial (resumability)
    analysis/           metrics.csv, figures/*.png|pdf, report.md
"""

from __future__ import annotations

import dataclasses
import json
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ConfigError, ParameterError, build, load_toml, require_range

from .participants import ParticipantTraits, draw_participants, load_population, model_matched
from .protocol import ProtocolConfig, Schedule, make_schedule
from .recommenders import STUDY_RECOMMENDERS, RecommenderSettings
from .trial import StudyContext, TrialJob
from .world import ModelLevelConfig

__all__ = ["SHARED_ARM", "PlantSample", "StudyConfig", "load_study_config", "study_participants", "study_jobs",
           "run_study", "write_study_files"]

#: Arm label of trials that do not depend on the recommender.
SHARED_ARM = "shared"


@dataclasses.dataclass(frozen=True)
class PlantSample:
    """Plant-level trials (lockstep MuJoCo runtime) run next to the model-level study."""

    trials: int = 0  # scheduled insertion trials drawn (0 = none); one in a recommender mode runs once per arm
    tasks: tuple[str, ...] = ("insertion",)
    modes: tuple[str, ...] = ("base", "full")
    duration: float = 30.0  # [s] longest simulated duration of a plant trial

    def __post_init__(self) -> None:
        if isinstance(self.trials, bool) or self.trials < 0:
            raise ParameterError(f"plant.trials must be an integer >= 0, got {self.trials!r}")
        require_range("plant.duration", self.duration, 1.0, 600.0)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """``configs/studies/study.toml`` / ``quick.toml``."""

    name: str = "study"
    seed: int = 0
    participants: int = 10
    arms: tuple[str, ...] = ("bandit", "stackelberg_discrete")
    mismatch: float = 1.0  # population mismatch level (0 = every participant model-matched)
    include_model_matched: bool = False  # add the model-matched participant as participant M
    engine: str = "exact"  # "exact" (FollowerOperator per trial) or "batched"
    batch_size: int = 64  # trials per unit with the batched engine
    protocol: ProtocolConfig = ProtocolConfig()
    population: str = "studies/participants"
    model_level: str = "studies/model_level"
    modes: str = ""  # "" = packaged configs/studies/modes.toml
    runtime_config: str = ""  # plant runtime config for the coordinator / nudge manager ("" = packaged)
    recommenders: RecommenderSettings = RecommenderSettings()
    plant: PlantSample = PlantSample()

    def __post_init__(self) -> None:
        if isinstance(self.participants, bool) or self.participants < 1:
            raise ParameterError(f"participants must be an integer >= 1, got {self.participants!r}")
        if not self.arms:
            raise ParameterError("arms must list at least one recommender")
        bad = [a for a in self.arms if a not in STUDY_RECOMMENDERS or a == "none"]
        if bad:
            raise ParameterError(f"arms {bad} are not recommenders; allowed: {[r for r in STUDY_RECOMMENDERS if r != 'none']}")
        if len(set(self.arms)) != len(self.arms):
            raise ParameterError(f"arms must be distinct, got {list(self.arms)}")
        require_range("mismatch", self.mismatch, 0.0, 10.0)
        if self.engine not in ("exact", "batched"):
            raise ParameterError(f"engine = {self.engine!r} must be 'exact' or 'batched'")
        if isinstance(self.batch_size, bool) or self.batch_size < 1:
            raise ParameterError(f"batch_size must be an integer >= 1, got {self.batch_size!r}")
        if self.seed < 0:
            raise ParameterError(f"seed must be >= 0, got {self.seed}")

    def context(self) -> StudyContext:
        pop = load_population(self.population)
        return StudyContext(model_level=ModelLevelConfig.load(self.model_level), modes_source=self.modes,
                            learning=pop.learning, recommenders=self.recommenders, runtime_config=self.runtime_config)

    def as_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), default=list))


def load_study_config(source: str | Path = "studies/study", **overrides: Any) -> StudyConfig:
    """A study config from TOML (``[study]`` keys at the top level, ``[protocol]``,
    ``[recommenders]``, ``[plant]`` tables), with keyword overrides (e.g. ``seed=3``)."""
    data = dict(load_toml(source))
    proto = data.pop("protocol", None)
    if isinstance(proto, str):
        data["protocol"] = load_toml(proto)
    elif proto is not None:
        base = load_toml("studies/protocol")
        merged = {**base, **{k: v for k, v in proto.items() if not isinstance(v, dict)}}
        for k, v in proto.items():
            if isinstance(v, dict):
                merged[k] = {**base.get(k, {}), **v}
        data["protocol"] = merged
    else:
        data["protocol"] = load_toml("studies/protocol")
    for k, v in overrides.items():
        if v is not None:
            data[k] = list(v) if isinstance(v, tuple) else v
    data["protocol"] = dict(data["protocol"])
    data["protocol"]["participants"] = int(data.get("participants", data["protocol"].get("participants", 10))) + \
        (1 if data.get("include_model_matched") else 0)
    cfg = build(StudyConfig, data, str(source))
    return cfg


def study_participants(config: StudyConfig) -> tuple[ParticipantTraits, ...]:
    """The participants of a study, drawn from its seed (plus the model-matched one, ``M``)."""
    from teleonudge.models.planner import SequencePlanner
    from teleonudge.models.tasks import load_task

    pop = load_population(config.population).population
    gear = load_task("gearbox")
    inputs = gear.planner_inputs()
    start = np.asarray(ModelLevelConfig.load(config.model_level).gearbox_start, dtype=float)
    order = SequencePlanner(*inputs).plan(start).sequence
    rng = np.random.default_rng(np.random.SeedSequence(entropy=config.seed, spawn_key=(0x5EED,)))
    people = draw_participants(config.participants, rng, pop, mismatch=config.mismatch, gearbox_parts=inputs.parts,
                               predecessors=inputs.predecessors, planner_order=order)
    if config.include_model_matched:
        people = people + (model_matched("M", order),)
    return people


def study_jobs(config: StudyConfig, schedule: Schedule, people: tuple[ParticipantTraits, ...], root: str | Path) -> list[TrialJob]:
    """Every trial of every arm (module docstring: shared trials once)."""
    from .modes import load_modes

    modes = load_modes(config.modes or None)
    traits = {p.participant_id: p for p in people}
    jobs: list[TrialJob] = []
    for spec in schedule.trials:
        if spec.participant not in traits:
            raise ConfigError(f"schedule participant {spec.participant!r} has no traits")
        if modes[spec.mode].uses_recommender:
            for arm in config.arms:
                jobs.append(TrialJob(spec, traits[spec.participant], arm, "", arm=arm))
        else:
            jobs.append(TrialJob(spec, traits[spec.participant], "none", "", arm=SHARED_ARM))
    return jobs


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("teleonudge", "numpy", "scipy", "casadi", "mujoco", "pandas", "matplotlib"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def write_study_files(config: StudyConfig, root: str | Path) -> tuple[Schedule, tuple[ParticipantTraits, ...]]:
    """Write (or check) study.json, the schedule and the participants; refuse a directory that
    holds a *different* study (resuming needs the same configuration and seed)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    people = study_participants(config)
    ids = [p.participant_id for p in people]
    schedule = make_schedule(config.protocol, config.seed, ids)
    meta = {"config": config.as_dict(), "versions": _versions()}
    path = root / "study.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if old.get("config") != meta["config"]:
            raise ConfigError(f"{root} holds a different study (study.json differs); use a new directory or the same "
                              "configuration and seed to resume")
    else:
        path.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    schedule.to_csv(root / "schedule.csv")
    (root / "schedule.txt").write_text(schedule.to_text())
    (root / "participants.json").write_text(json.dumps([p.as_dict() for p in people], indent=1, sort_keys=True) + "\n")
    return schedule, people


def run_study(config: StudyConfig, root: str | Path, executor: Any, analyze: bool = True,
              max_trials: int | None = None) -> dict[str, Any]:
    """Run (or resume) the study into ``root`` and, with ``analyze``, write the analysis.
    ``max_trials`` stops after that many *new* trials (to test resumability)."""
    from .executors import WorkUnit, pending
    from .trial import gain_key

    root = Path(root)
    schedule, people = write_study_files(config, root)
    jobs = study_jobs(config, schedule, people, root)
    context = config.context()
    todo = pending(root, jobs)
    if max_trials is not None:
        todo = todo[:max_trials]
    # derive the follower gains once per distinct model (in parallel), then run the trials
    reps: dict[tuple[str, str], TrialJob] = {}
    for j in todo:
        reps.setdefault(gain_key(j, context), j)
    if reps:
        from .executors import Progress

        units = [WorkUnit((j,), "prepare") for j in reps.values()]
        executor.map_units(units, context, lambda u, r: None, Progress(len(units), "gain sets", executor.progress))
    summaries = executor.run(root, todo, context, engine=config.engine, batch_size=config.batch_size)
    out: dict[str, Any] = {"root": str(root), "trials": len(jobs), "run_now": len(todo), "summaries": summaries}
    if config.plant.trials and max_trials is None:
        from .plant_level import run_plant_sample

        out["plant"] = run_plant_sample(config, people, root, executor)
    if analyze and max_trials is None:
        from .analysis import analyze_study

        out["analysis"] = analyze_study(root)
    return out
