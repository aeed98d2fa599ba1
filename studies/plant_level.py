"""Plant-level trials: the same simulated participants and feedback modes on the lockstep
MuJoCo runtime of the plant (:mod:`teleonudge.plant.runtime`), writing the same logs.

The plant builds its follower operator (:class:`~teleonudge.plant.operators.FollowerDriver`,
its internal model matched to the plant's gains); :class:`PlantParticipant` wraps it with the
participant's traits: its OperatorParams after learning and fatigue, the Smith predictor over
its reaction delay (as at model level), attention to cues (an unnoticed cue is hidden from it)
and perceived parameters (:func:`~teleonudge.studies.participants.perceive_assist`). The
recommender runs inside the trial's :class:`~teleonudge.studies.modes.ModeGate`. A
``trial.json`` sidecar carries the scheduled trial (participant, mode, time limit ...) for the
metrics, since the plant's start mark holds only the runtime's fields.

The plant runtime runs the insertion task (its gearbox operator needs grasp logic the plant has
not built yet) and renders haptics in every mode it runs, so the plant sample is drawn from the
insertion trials of the modes in ``[plant].modes`` (default base and full).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ConfigError
from teleonudge.models.vocabulary import AssistParams, Cue, CueCatalogue

from .participants import ParticipantTraits, perceive_assist, trial_condition
from .trial import StudyContext, TrialJob, _fixed_parameters, _Follower

__all__ = ["PlantParticipant", "HeldToNextDistribution", "run_plant_trial", "plant_sample_jobs", "run_plant_sample"]


class PlantParticipant:
    """The plant's follower driver with a participant's traits (module docstring); satisfies
    the plant's Operator protocol (``period``, ``reset``, ``act``, ``done``)."""

    def __init__(self, driver: Any, traits: ParticipantTraits, operator_params: Any, rng: np.random.Generator) -> None:
        self.driver = driver
        self.traits = traits
        self.rng = rng
        self.period = driver.period
        driver.operator_params = operator_params
        self._shown: frozenset[Cue] = frozenset()
        self._noticed: set[Cue] = set()
        self._actual: AssistParams | None = None
        self._perceived: AssistParams | None = None

    def _filtered(self, obs: Any) -> Any:
        shown = frozenset(obs.cues)
        onset = sorted(shown - self._shown, key=lambda c: c.value)
        self._noticed = {c for c in self._noticed if c in shown} | {c for c in onset if self.rng.random() < self.traits.attention}
        self._shown = shown
        if self._actual is None:
            self._actual = self._perceived = obs.assist
        elif obs.assist != self._actual:
            self._perceived = perceive_assist(self._perceived, self._actual, obs.assist, self.traits)
            self._actual = obs.assist
        return obs._replace(cues=frozenset(self._noticed), assist=self._perceived)

    def _own_follower(self) -> None:
        """The driver's follower as the participant's :class:`~teleonudge.studies.trial._Follower`
        (its forward model over the reaction delay; without it a 60 ms delay makes the follower's
        gains oscillate and the peg never reaches the hole). The driver's compiled EKF step stays:
        the kernel predicts the posterior mean through the pending commands itself
        (:meth:`_Follower.compiled_command_inputs`). Checked at every step, since the driver
        makes a fresh follower after a clutch."""
        fo = self.driver.follower
        if fo is not None and type(fo) is not _Follower:
            fo.__class__ = _Follower

    def reset(self, obs: Any) -> None:
        self.driver.reset(self._filtered(obs))
        self._own_follower()

    def act(self, obs: Any) -> np.ndarray:
        self._own_follower()
        u = self.driver.act(self._filtered(obs))
        self._own_follower()
        return u

    @property
    def done(self) -> bool:
        return self.driver.done

    @property
    def phase(self) -> str | None:
        return self.driver.phase


class HeldToNextDistribution:
    """A recommender whose nudges last ``hold`` (half a distribution period) longer. The lockstep runtime
    distributes before it decides on a shared tick, so a nudge of one decision period expires
    at the distribution that precedes its successor, and the base parameters were in force for
    one distribution period after every decision (the insertion helper blinked off 0.1 s in
    every 0.5 s and the peg jammed at the hole mouth). Held half a period longer, the previous
    nudge stays in force until the next one is distributed and has expired by then, so no two
    nudges are ever live at the same distribution (model level decides first: no gap there)."""

    def __init__(self, inner: Any, hold: float) -> None:
        self.inner = inner
        self.hold = float(hold)  # [s]
        self.source = getattr(inner, "source", "")

    def decide(self, snapshot: Any) -> Any:
        nudge = self.inner.decide(snapshot)
        if nudge is None or not nudge.duration:
            return nudge
        return dataclasses.replace(nudge, duration=float(nudge.duration) + self.hold)

    def observe(self, outcome: Any) -> None:
        self.inner.observe(outcome)


def run_plant_trial(job: TrialJob, context: StudyContext, duration: float) -> dict[str, Any]:
    """One plant-level trial of ``job`` (insertion) into ``job.out``; returns the summary."""
    from teleonudge.plant.nudge import NudgeConfig
    from teleonudge.plant.runtime import LockstepRuntime, TrialSpec as PlantTrialSpec

    from .modes import ModeGate
    from .recommenders import context_from_runtime, make_recommender

    spec, traits = job.spec, job.traits
    if spec.task != "insertion":
        raise ConfigError(f"plant-level trials run the insertion task; trial {spec.trial_id} is {spec.task!r}")
    modes = context.modes()
    mode = modes[spec.mode]
    fixed = _fixed_parameters(mode, traits)
    streams = np.random.SeedSequence(spec.seed).spawn(3)
    rng_participant = np.random.default_rng(streams[0])
    rng_recommender = np.random.default_rng(streams[1])
    nudge_config = NudgeConfig.from_config(context.runtime_config or None)
    period = 1.0 / nudge_config.decision_rate_hz
    out = Path(job.out)
    seed = int(np.random.SeedSequence(spec.seed).generate_state(1)[0] >> 1)
    rt = LockstepRuntime(PlantTrialSpec(task="insertion", recommender=None, recommender_name=job.arm or job.recommender,
                                        operator="follower", duration=min(duration, spec.time_limit), seed=seed, out=out,
                                        initial_assist=fixed, config_path=context.runtime_config or None))
    inner = None
    if mode.uses_recommender:
        # a Stackelberg leader reasons through this trial's follower model (the model-matched
        # internal model of the plant's follower driver, read before the participant wraps it)
        rctx = context_from_runtime(rt.follower_model(), "insertion") if job.recommender.startswith("stackelberg") else None
        inner = make_recommender(job.recommender, rng_recommender, context=rctx, settings=context.recommenders, base=fixed)
    gate = ModeGate(mode, inner, fixed, modes.helper, CueCatalogue.default(), period)
    rt.host(HeldToNextDistribution(gate, 0.5 / nudge_config.distribution_rate_hz), job.arm or job.recommender)
    cond = trial_condition(traits, spec.index, rt.operator.period, context.learning)
    rt.operator = PlantParticipant(rt.operator, traits, cond.operator, rng_participant)
    summary = rt.run()
    side = {"trial_id": spec.trial_id, "participant": spec.participant, "task": spec.task, "mode": spec.mode,
            "recommender": job.recommender if mode.uses_recommender else "none", "arm": job.arm or job.recommender,
            "fidelity": "plant", "index": spec.index, "task_trial": spec.task_trial, "repetition": spec.repetition,
            "peg": spec.peg, "time_limit": min(duration, spec.time_limit), "training": spec.training,
            "seed": spec.seed, "mismatch": traits.mismatch}
    (out / "trial.json").write_text(json.dumps(side, sort_keys=True, indent=1) + "\n")
    stable = {k: v for k, v in summary.items() if k not in ("wall_time", "realtime_factor")}
    (out / "summary.json").write_text(json.dumps(stable, sort_keys=True, indent=1, default=str) + "\n")
    return {"trial_id": spec.trial_id, "key": job.key, "participant": spec.participant, "task": spec.task,
            "mode": spec.mode, "recommender": job.recommender, "arm": job.arm or job.recommender, "fidelity": "plant",
            "success": bool(summary["success"]), "completion_time": summary["completion_time"],
            "simulated_time": summary["simulated_time"], "wall_time": summary["wall_time"],
            "realtime_factor": summary["realtime_factor"], "decisions": summary["decisions"]}


def plant_sample_jobs(config: Any, people: tuple[ParticipantTraits, ...]) -> list[TrialJob]:
    """``config.plant.trials`` scheduled insertion trials, taken in schedule order and in turn
    from each of the sample's modes (so that every mode of ``[plant].modes`` is sampled); a
    trial in a mode with a recommender is run once per arm (paired, as at model level), one in
    a mode without one once (arm ``shared``)."""
    from .modes import load_modes
    from .protocol import make_schedule
    from .study import SHARED_ARM

    if "insertion" not in config.plant.tasks:
        raise ConfigError("plant.tasks must include 'insertion' (the task the plant runtime runs)")
    modes = load_modes(config.modes or None)
    unknown = [m for m in config.plant.modes if m not in modes.modes]
    if unknown:
        raise ConfigError(f"plant.modes {unknown} are not feedback modes; allowed: {list(modes.order)}")
    traits = {p.participant_id: p for p in people}
    schedule = make_schedule(config.protocol, config.seed, list(traits))
    queues = [[t for t in schedule.trials if t.task == "insertion" and not t.training and t.mode == m]
              for m in config.plant.modes]
    picks = []
    while len(picks) < config.plant.trials and any(queues):
        for q in queues:
            if q and len(picks) < config.plant.trials:
                picks.append(q.pop(0))
    jobs = []
    for spec in picks:
        if modes[spec.mode].uses_recommender:
            jobs += [TrialJob(spec, traits[spec.participant], arm, "", arm=arm) for arm in config.arms]
        else:
            jobs.append(TrialJob(spec, traits[spec.participant], "none", "", arm=SHARED_ARM))
    return jobs


def run_plant_sample(config: Any, people: tuple[ParticipantTraits, ...], root: str | Path, executor: Any = None) -> dict[str, Any]:
    """Run the plant-level sample into ``root/plant`` (resumable like the model level) and
    analyse it into ``root/plant/analysis``."""
    from .analysis import analyze
    from .executors import LocalExecutor

    proot = Path(root) / "plant"
    jobs = plant_sample_jobs(config, people)
    ex = executor or LocalExecutor(workers=0)
    context = dataclasses.replace(config.context())
    summaries = ex.run(proot, jobs, (context, config.plant.duration), engine="plant")
    out = {"root": str(proot), "trials": len(jobs), "summaries": summaries}
    if jobs:
        out["analysis"] = analyze(proot / "logs", proot / "analysis", None)
    return out
