"""One model-level trial: the symbolic world, a simulated participant built on the follower
operator, the plant's task coordinator and nudge manager hosting a recommender inside a
feedback mode, and every log in the plant's formats.

Schedule (one model step dt = 0.01 s of :class:`~teleonudge.models.world.ModelWorld`):

=====================  ===========  ==============================================================
what                   rate         where
=====================  ===========  ==============================================================
world + participant    1/dt         :class:`~teleonudge.follower.operator.FollowerOperator` (EKF
                                    belief, phase LQG) acting on what the participant perceives
sensor logs            1/dt / n     ``arm.csv``, ``haptic.csv`` (plant schemas; joint columns NaN:
                                    the model has no arm joints; ``head.csv`` header only)
coordination           f_dist       :class:`~teleonudge.plant.coordinator.TaskCoordinator` (intent,
+ distribution                      planner, target, warnings) and
                                    :meth:`~teleonudge.plant.nudge.NudgeManager.distribute`
decisions              f_nudge      snapshot -> nudge manager -> :class:`~teleonudge.studies.modes.ModeGate`
                                    -> recommender; the previous decision's outcome first
=====================  ===========  ==============================================================

The participant (:class:`SimulatedParticipant`) perceives the world through the observation
model (with its own perception-noise scale), notices each cue with probability ``attention``,
follows a noticed suggestion or warning with probability ``compliance``, perceives parameter
changes through :func:`~teleonudge.studies.participants.perceive_assist`, chooses gearbox parts
by :func:`~teleonudge.studies.participants.choose_part`, and drives the follower's phases on the
true state (as :func:`~teleonudge.follower.simulate.simulate_follower`). Guidance pulls towards
the *coordinator's* target (what the system believes the operator is after), as in the plant.

Task events (``note`` records with ``text = "task_event"``): ``grasp`` when a part's first
place-referenced phase begins; ``place`` when its last phase is reached and it is admissible;
``inadmissible_attempt`` when it is not (the part goes back to its pick pose, as the thesis's
experimenter returns dropped parts, and the participant chooses again); ``insertion_complete``
and ``success`` when the peg tip is ``insertion_depth`` below the mouth within
``insertion_lateral`` of its axis (the coordinator's criterion); ``suggestion_followed`` /
``warning_heeded`` when a cue changed the participant's choice. The trial ends
``success_hold`` after success, or at the time limit (a timeout is a failure).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time as _time
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.follower.operator import FollowerOperator, GroundTruthPhases, OperatorParams
from teleonudge.models.config import ParameterError
from teleonudge.models.observation import INFO_CUES, ObservationModel, ObservationParams
from teleonudge.models.vocabulary import AssistParams, Cue, CueCatalogue, Outcome, TaskEvent

from . import cache
from .modes import FeedbackMode, ModeGate, ModeSet, load_modes, mode_teleop_params
from .participants import LearningConfig, ParticipantTraits, choose_part, perceive_assist, trial_condition
from .protocol import TrialSpec
from .recommenders import RecommenderContext, RecommenderSettings, make_recommender
from .world import ModelLevelConfig, TaskWorld, reanchor_matrix, task_world

__all__ = ["TrialJob", "StudyContext", "SimulatedParticipant", "run_model_trial", "prepare_trial", "gain_key",
           "scaled_observation_params"]

_TOP_DOWN_QUAT = np.array([0.0, 1.0, 0.0, 0.0])  # TCP pointing down (top_down_rotation(0)) as w, x, y, z
_INFO = frozenset(INFO_CUES)


@dataclasses.dataclass(frozen=True)
class StudyContext:
    """Everything a worker needs besides the trial itself (all picklable)."""

    model_level: ModelLevelConfig = ModelLevelConfig()
    modes_source: str = ""  # "" = packaged configs/studies/modes.toml
    learning: LearningConfig = LearningConfig()
    recommenders: RecommenderSettings = RecommenderSettings()
    runtime_config: str = ""  # plant runtime config ([coordinator], [nudge]); "" = packaged

    def modes(self) -> ModeSet:
        return load_modes(self.modes_source or None)


@dataclasses.dataclass(frozen=True)
class TrialJob:
    """One trial to run: the scheduled trial, the participant, the recommender and where its
    logs go (a directory that must not exist yet, or be empty)."""

    spec: TrialSpec
    traits: ParticipantTraits
    recommender: str
    out: str
    arm: str = ""  # the study arm (default: the recommender's name)

    @property
    def key(self) -> str:
        return f"{self.arm or self.recommender}/{self.spec.trial_id}"


def scaled_observation_params(base: ObservationParams, scale: float) -> ObservationParams:
    """The world's perception noise: every standard deviation of ``base`` times ``scale``
    (the switched-off cue level, the contact-indicator scale and the distance smoothing stay)."""
    keep = {"inactive_std", "distance_smoothing", "contact_force_scale"}
    return dataclasses.replace(base, **{f.name: getattr(base, f.name) * scale
                                        for f in dataclasses.fields(base) if f.name not in keep})


class _Follower(FollowerOperator):
    """The follower operator with a feedback gain factor (a heeded speed warning slows it) and,
    with a reaction delay, an internal forward model over it: the LQG acts on the belief mean
    predicted through the commands already issued but not yet executed (a Smith predictor —
    for a linear plant with an input delay the optimal LQR law is u(t) = -K x(t + delay);
    cf. the cerebellar forward-model account of Miall et al. 1993). Without it the follower's
    gains, derived without the delay, go unstable at 50 ms of reaction delay (measured)."""

    gain_factor = 1.0

    def command(self, theta: np.ndarray, phase: str, target: np.ndarray) -> np.ndarray:
        if self.reaction_steps and self._pending:
            th = np.array(theta, dtype=float)
            th[4:] = target
            mean = self.belief.mean
            x = mean
            for pending in self._pending:
                x = self.model.step(x, pending, th)
            self.belief.mean = x
            try:
                u = super().command(theta, phase, target)
            finally:
                self.belief.mean = mean
        else:
            u = super().command(theta, phase, target)
        if self.gain_factor == 1.0:
            return u
        th = np.array(theta, dtype=float)
        th[4:] = target
        _, u_ref, _ = self._reference(phase, th)
        return np.clip(u_ref + self.gain_factor * (u - u_ref), -self.params.max_force, self.params.max_force)

    # the compiled EKF step (FollowerOperator.compiled) reproduces this command: the posterior
    # mean predicted through the pending commands, then the LQG law and the gain factor
    compiled_command = command

    def compiled_command_inputs(self, theta: np.ndarray) -> tuple[np.ndarray, float]:
        pending = np.array(self._pending, dtype=float) if self.reaction_steps and self._pending else self._no_forward
        return pending, float(self.gain_factor)


class SimulatedParticipant:
    """A participant in one trial (module docstring): a :class:`FollowerOperator` plus the
    bounded-rationality behaviour of its :class:`ParticipantTraits`."""

    def __init__(self, traits: ParticipantTraits, operator: OperatorParams, slip_probability: float, world: TaskWorld,
                 model: Any, observation: ObservationModel, gains: Any, rng: np.random.Generator, x0: np.ndarray,
                 assist: AssistParams, config: ModelLevelConfig, catalogue: CueCatalogue) -> None:
        self.traits = traits
        self.world = world
        self.model = model
        self.rng = rng
        self.config = config
        self.catalogue = catalogue
        self.slip_probability = slip_probability
        self.phases = gains.phases
        self.perceived = assist
        self.actual = assist
        theta = model.theta(assist, model.params.axis_offset())
        self.follower = _Follower(model, observation, gains, operator, rng, x0, theta, observation.phi())
        self.noticed: set[Cue] = set()
        self._shown: frozenset[Cue] = frozenset()
        self._indicators_seen: set[Cue] = set()
        self._next_glance = 0.0
        self._slow_until = -math.inf
        self.part: str | None = None
        self.reason = ""
        self.truth: GroundTruthPhases | None = None
        self.targets: dict[str, np.ndarray] | np.ndarray = np.zeros(3)
        self.last_u = np.zeros(model.nu)

    # -- phases and goals ----------------------------------------------------------------------
    def start(self, targets: dict[str, np.ndarray] | np.ndarray, part: str | None, reason: str) -> None:
        """Begin the phases towards ``targets`` (model frame) for ``part``."""
        self.part, self.reason = part, reason
        self.targets = targets
        self.truth = GroundTruthPhases(self.phases, self.model)

    @property
    def phase(self) -> str:
        return self.truth.current if self.truth is not None else self.phases.phases[0].name

    def goal(self) -> np.ndarray:
        return self.truth.target_for(self.phase, self.targets)

    def satisfice(self, tool: np.ndarray, t: float, factor: float) -> bool:
        """Accept the current phase if the tool is within ``factor`` x its tolerance of the
        phase reference (the follower's GroundTruthPhases rule with a looser tolerance)."""
        tr = self.truth
        spec = tr.phases.phases[tr.index]
        err = float(np.linalg.norm((tool - tr.reference(spec.name, self.targets))[:3]))
        if err > factor * spec.tolerance:
            return False
        if tr.index + 1 < len(tr.phases.phases):
            tr.index += 1
            tr.entered_at[tr.index] = t
        elif tr.completed_at is None:
            tr.completed_at = t
        return True

    def recalibrate(self) -> bool:
        """Take the actual parameters as perceived (True if they differed)."""
        changed = self.perceived != self.actual
        self.perceived = self.actual
        return changed

    # -- what the participant takes in -----------------------------------------------------------
    def perceive_parameters(self, actual: AssistParams) -> None:
        if actual != self.actual:
            self.perceived = perceive_assist(self.perceived, self.actual, actual, self.traits)
            self.actual = actual

    def see_cues(self, t: float, shown: frozenset[Cue], indicators: frozenset[Cue]) -> list[Cue]:
        """Update what is noticed; returns the cues noticed at their onset now."""
        onset = [c for c in sorted(shown - self._shown, key=lambda c: c.value)]
        new = [c for c in onset if self.rng.random() < self.traits.attention]
        self.noticed = {c for c in self.noticed if c in shown} | set(new)
        self._shown = shown
        if t + 1e-12 >= self._next_glance:
            self._indicators_seen = {c for c in sorted(indicators, key=lambda c: c.value) if self.rng.random() < self.traits.attention}
            self._next_glance = t + self.config.glance_period
        return new

    def phi(self) -> np.ndarray:
        return ObservationModel.phi(tuple((self.noticed | self._indicators_seen) & _INFO))

    def heed_speed_warning(self, t: float, duration: float) -> bool:
        if self.rng.random() < self.traits.compliance:
            self._slow_until = t + duration
            return True
        return False

    def complies(self) -> bool:
        return bool(self.rng.random() < self.traits.compliance)

    # -- acting ----------------------------------------------------------------------------------------
    def act(self, t: float, y: np.ndarray) -> np.ndarray:
        goal = self.goal()
        theta = self.model.theta(self.perceived, goal)
        self.follower.gain_factor = self.config.speed_warning_slowdown if t < self._slow_until else 1.0
        u = self.follower.act(y, theta, self.phi(), self.phase, goal)
        self.last_u = u
        return u

    def reanchor(self, matrix: np.ndarray) -> None:
        b = self.follower.belief
        b.mean = matrix @ b.mean
        b.cov = matrix @ b.cov @ matrix.T
        b.mean_post, b.cov_post = b.mean, b.cov

    @property
    def belief_std(self) -> float:
        return float(math.sqrt(max(0.0, float(np.mean(self.follower.belief.variance_of("robot_position"))))))


@functools.lru_cache(maxsize=16)
def _gain_grid(cfg: ModelLevelConfig) -> tuple[AssistParams, ...]:
    base = cache.config(AssistParams.base)
    return tuple(base.replace(guidance_scale=g, workspace_scale=w, haptic_resistance_scale=r)
                 for g in cfg.guidance_grid for w in cfg.workspace_grid for r in cfg.resistance_grid)


def _fixed_parameters(mode: FeedbackMode, traits: ParticipantTraits) -> AssistParams:
    base = cache.config(AssistParams.base)
    if mode.manual_adjustment and traits.preferred_workspace_scale is not None:
        return base.replace(workspace_scale=traits.preferred_workspace_scale)
    return base


@functools.cache
def _simulated_log_config():
    """The plant's log config without the fsync on close: a simulated trial's logs can be made
    again from its seed (a study re-runs a trial that did not finish), and four fsyncs of a
    trial's files cost milliseconds on a disk. Flushing is the plant's (complete lines, at most
    ``flush_interval`` of log time lost if the process dies)."""
    from teleonudge.plant.logs import LogConfig

    return dataclasses.replace(LogConfig.from_config(), fsync_on_close=False)


def _intent_config():
    from teleonudge.follower.intent import IntentConfig

    return IntentConfig.from_config()


def prepare_trial(job: TrialJob, context: StudyContext = StudyContext()) -> str:
    """Derive (or load) and cache what ``job`` needs offline: the follower gains and the batched
    engine's steady-state belief regimes (:func:`~teleonudge.studies.batch.prepare_beliefs`);
    returns the fingerprint of the trial's teleoperation model."""
    from .batch import prepare_beliefs

    modes = context.modes()
    mode = modes[job.spec.mode]
    cfg = context.model_level
    world = task_world(job.spec.task, cfg, job.spec.peg)
    params = mode_teleop_params(mode, world.params, modes.rendering)
    gains = cache.gains_for(params, job.spec.task, _gain_grid(cfg))
    obs_internal = cache.observation_model(params, cache.config(ObservationParams.from_config, cfg.teleop))
    prepare_beliefs(cache.teleop_model(params), obs_internal, gains, job.spec.task)
    return params.fingerprint()


def gain_key(job: TrialJob, context: StudyContext = StudyContext()) -> tuple[str, str]:
    """(task, fingerprint of the trial's teleoperation model): trials with equal keys share gains."""
    modes = context.modes()
    world = task_world(job.spec.task, context.model_level, job.spec.peg)
    return job.spec.task, mode_teleop_params(modes[job.spec.mode], world.params, modes.rendering).fingerprint()


def run_model_trial(job: TrialJob, context: StudyContext = StudyContext()) -> dict[str, Any]:
    """Run ``job`` at model level, write its logs into ``job.out`` and return its summary."""
    return _ModelTrial(job, context).run()


class _ModelTrial:
    def __init__(self, job: TrialJob, context: StudyContext, batched: bool = False) -> None:
        from teleonudge.plant.coordinator import CoordinatorConfig, TaskCoordinator
        from teleonudge.plant.logs import TrialLogs
        from teleonudge.plant.nudge import NudgeConfig, NudgeManager

        self.job, self.ctx = job, context
        spec, traits = job.spec, job.traits
        cfg = context.model_level
        self.cfg = cfg
        modes = cache.config(load_modes, context.modes_source or None)
        self.mode = modes[spec.mode]
        self.world_def = task_world(spec.task, cfg, spec.peg)
        params = mode_teleop_params(self.mode, self.world_def.params, modes.rendering)
        self.model = cache.teleop_model(params)
        self.dt = params.dt
        obs_nominal = cache.config(ObservationParams.from_config, cfg.teleop)
        obs_internal = cache.observation_model(params, obs_nominal)
        self.obs_world_nominal, self.obs_internal = obs_nominal, obs_internal
        # the batched engine scales the nominal noise per participant itself (no model per participant)
        self.obs_world = obs_internal if batched else cache.observation_model(
            params, scaled_observation_params(obs_nominal, traits.perception_noise_scale))
        self.gains = cache.gains_for(params, spec.task, _gain_grid(cfg))
        cond = trial_condition(traits, spec.index, self.dt, context.learning)
        streams = np.random.SeedSequence(spec.seed).spawn(4)
        self.rng_world = np.random.default_rng(streams[0])
        self.rng_perception = np.random.default_rng(streams[1])
        rng_participant = np.random.default_rng(streams[2])
        rng_recommender = np.random.default_rng(streams[3])
        self.catalogue = CueCatalogue.default()
        self.fixed = _fixed_parameters(self.mode, traits)
        rt = context.runtime_config or None
        self.nudge_config = cache.config(NudgeConfig.from_config, rt)
        period = 1.0 / self.nudge_config.decision_rate_hz
        inner = None
        if self.mode.uses_recommender:
            wd = self.world_def
            target_offset = 0.0
            if spec.task == "insertion":  # the coordinator's target TCP pose is at full depth; phases refer to the mouth
                target_offset = float(wd.task.receptacle.hole_depth) - wd.tool_offset
            rctx = RecommenderContext(task=spec.task, follower_params=params, observation_params=obs_nominal,
                                      gains=self.gains, operator_params=OperatorParams(), decision_period=period,
                                      base_position=tuple(float(v) for v in wd.tool0_w - wd.p_bh),
                                      tool_offset=wd.tool_offset, target_offset=target_offset)
            inner = make_recommender(job.recommender, rng_recommender, context=rctx, settings=context.recommenders,
                                     base=self.fixed)
        self.gate = ModeGate(self.mode, inner, self.fixed, modes.helper, self.catalogue, period)
        out = Path(job.out)
        out.mkdir(parents=True, exist_ok=True)
        self.logs = TrialLogs(out, _simulated_log_config())
        self.nudge = NudgeManager(self.gate, self.nudge_config, base=self.fixed, log=self.logs.recommender)
        self.coordinator = TaskCoordinator(self.world_def.task, cache.config(CoordinatorConfig.from_config, rt),
                                           cache.config(_intent_config))
        self.div_coord = self._divider(self.nudge_config.distribution_rate_hz, "distribution_rate_hz")
        self.div_decide = self._divider(self.nudge_config.decision_rate_hz, "decision_rate_hz")
        self.div_oplog = self._divider(cfg.operator_log_rate_hz, "operator_log_rate_hz")
        self.assist = self.fixed
        theta0 = self.model.theta(self.fixed, self.model.params.axis_offset())
        x0 = self.model.rest_state(theta0)
        from teleonudge.models.world import ModelWorld

        self.world = ModelWorld(self.model, self.obs_world, x0, theta0, self.rng_world)
        self.participant = SimulatedParticipant(traits, cond.operator, cond.slip_probability, self.world_def, self.model,
                                                obs_internal, self.gains, rng_participant, x0, self.fixed, cfg, self.catalogue)
        self.shown: frozenset[Cue] = frozenset()
        self.events: list[TaskEvent] = []
        self.placed: set[str] = set()
        self.grasped: str | None = None
        self.success_at: float | None = None
        self.last_decision = None
        self.last_decision_t = 0.0
        self._last_target: str | None = None
        self._placed_events: list[str] = []
        self.counts = {"inadmissible_attempts": 0, "suggestions_followed": 0, "warnings_heeded": 0, "decisions": 0}
        self._state: Any = None
        self._seq_planner: Any = None
        self._progress_at = 0.0
        self._stalls = 0
        self._now = 0.0

    def _divider(self, rate: float, name: str) -> int:
        n = 1.0 / (rate * self.dt)
        if abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise ParameterError(f"{name} = {rate} Hz must divide the model rate {1.0 / self.dt:g} Hz")
        return int(round(n))

    # -- geometry helpers ---------------------------------------------------------------------------
    @property
    def tool_m(self) -> np.ndarray:
        return self.world.robot_position

    def tool_w(self) -> np.ndarray:
        return self.world_def.to_world(self.tool_m)

    def tcp_w(self) -> np.ndarray:
        return self.world_def.tcp_world(self.tool_m)

    def object_poses(self, tool_w: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Every part's pose (7,) in {W}; ``tool_w``: the tool point in {W} if the caller has it."""
        wd = self.world_def
        tool = self.tool_w() if tool_w is None else tool_w
        if wd.task_name == "insertion":
            return {wd.task.active_peg: np.concatenate([tool, [1.0, 0.0, 0.0, 0.0]])}
        tcp = tool + [0.0, 0.0, wd.tool_offset]  # TaskWorld.tcp_world of the same point
        out = {}
        for p in wd.parts:
            where = "placed" if p in self.placed else ("held" if p == self.grasped else "pick")
            out[p] = wd.part_frame_w(p, where, tcp)
        return out

    def _planner(self) -> Any:
        if self._seq_planner is None:
            from teleonudge.models.planner import SequencePlanner

            wd = self.world_def
            parts = wd.parts
            self._seq_planner = SequencePlanner(parts, {p: wd.pick_w(p) for p in parts}, {p: wd.place_w(p) for p in parts},
                                                wd.predecessors())
        return self._seq_planner

    # -- the participant's task -------------------------------------------------------------------------
    def _next_part(self, t: float) -> None:
        wd = self.world_def
        unplaced = [p for p in wd.parts if p not in self.placed]
        if not unplaced:
            return
        planner = self._planner()
        admissible = frozenset(planner.admissible(self.placed)) if wd.task_name == "gearbox" else frozenset(unplaced)
        nxt = planner.recommend(self.tcp_w(), self.placed) if wd.task_name == "gearbox" else None
        if wd.task_name == "training":
            nxt = min(unplaced, key=lambda p: float(np.linalg.norm(wd.pick_w(p) - self.tcp_w())))
        part, why = choose_part(unplaced, admissible, nxt, self.participant.traits, self.participant.slip_probability,
                                self.participant.rng)
        self._start_part(part, why)

    def _start_part(self, part: str, why: str) -> None:
        wd = self.world_def
        targets = {"pick": wd.to_model(wd.pick_w(part)), "place": wd.to_model(wd.place_w(part))}
        self.participant.start(targets, part, why)
        self._progress_at, self._stalls = self._now, 0

    def _event(self, t: float, event: TaskEvent, **fields: Any) -> None:
        self.events.append(event)
        self.logs.recommender.note(t, "task_event", event=event.value, **fields)

    def _task_step(self, t: float) -> None:
        """Advance the participant's phases on the true state and apply grasps/places."""
        p = self.participant
        wd = self.world_def
        if self.success_at is not None and wd.task_name != "insertion":
            return  # assembled: the participant waits for the end of the trial
        before = (p.truth.index, p.truth.completed_at)
        p.truth.update(self.tool_m, p.targets, t)
        if (p.truth.index, p.truth.completed_at) != before:
            self._progress_at, self._stalls = t, 0
        elif t - self._progress_at >= self.cfg.stall_time:
            self._progress_at = t
            self._stalls += 1
            if self._stalls == 1 and p.recalibrate():
                self.logs.recommender.note(t, "participant", event="recalibrated", phase=p.phase)
            elif p.satisfice(self.tool_m, t, self.cfg.stall_tolerance_factor):
                self.logs.recommender.note(t, "participant", event="satisficed", phase=p.phase)
                self._stalls = 0
        before = before[0]
        if wd.task_name == "insertion":
            if self.success_at is None:
                cc = self.coordinator.config
                mouth = wd.mouth_w()
                tip = self.tool_w()
                depth, lateral = float(mouth[2] - tip[2]), float(np.hypot(*(tip[:2] - mouth[:2])))
                if depth >= cc.insertion_depth and lateral <= cc.insertion_lateral:
                    self.success_at = t
                    self._placed_events.append(wd.task.active_peg)
                    self._event(t, TaskEvent.insertion_complete, part=wd.task.active_peg, depth=depth, lateral=lateral)
                    self._event(t, TaskEvent.success)
                    self.logs.recommender.success(t, True, task="insertion", part=wd.task.active_peg)
                elif p.truth.done:  # back up without the peg in: try again from the approach
                    self.logs.recommender.note(t, "participant", event="retry", phase=p.phase)
                    p.start(p.targets, p.part, "retry")
                    self._progress_at, self._stalls = t, 0
            return
        if p.truth.index != before and self.grasped is None:
            entered = p.phases.phases[p.truth.index]
            if entered.target == "place":
                self.grasped = p.part
                self._event(t, TaskEvent.grasp, part=p.part)
        if p.truth.done:
            part = p.part
            admissible = wd.task_name != "gearbox" or self._planner().is_admissible(part, self.placed)
            self.grasped = None
            if admissible:
                self.placed.add(part)
                self._placed_events.append(part)
                self._event(t, TaskEvent.place, part=part)
                if len(self.placed) == len(wd.parts) and self.success_at is None:
                    self.success_at = t
                    self._event(t, TaskEvent.success)
                    self.logs.recommender.success(t, True, task=wd.task_name)
                    return
            else:
                self.counts["inadmissible_attempts"] += 1
                self._event(t, TaskEvent.inadmissible_attempt, part=part,
                            missing=sorted(self._planner().predecessors[part] - self.placed))
            self._next_part(t)

    def _react_to_cues(self, t: float, noticed: list[Cue]) -> None:
        """A noticed suggestion / warning may change the participant's choice."""
        p = self.participant
        st = self.coordinator.state
        wd = self.world_def
        if wd.task_name != "gearbox":
            for c in noticed:
                if c is Cue.speed_warning and p.heed_speed_warning(t, self.gate.decision_period * 3):
                    self.counts["warnings_heeded"] += 1
                    self._event(t, TaskEvent.warning_heeded, cue=c.value)
            return
        for c in noticed:
            if c is Cue.speed_warning:
                if p.heed_speed_warning(t, self.gate.decision_period * 3):
                    self.counts["warnings_heeded"] += 1
                    self._event(t, TaskEvent.warning_heeded, cue=c.value)
                continue
            if c not in (Cue.target_highlight, Cue.admissible_warning):
                continue
            suggested = st.soft_suggestion or st.planner_next
            if suggested is None or suggested == p.part or suggested in self.placed:
                continue
            if c is Cue.admissible_warning and self._planner().is_admissible(p.part, self.placed):
                continue  # the warning is about another part than the one pursued
            if not p.complies():
                continue
            if self.grasped is not None and c is Cue.target_highlight:
                continue  # a carried part is placed first
            if self.grasped is not None:
                self.grasped = None  # puts the inadmissible part back
            self._start_part(suggested, "suggestion" if c is Cue.target_highlight else "warning")
            key = "suggestions_followed" if c is Cue.target_highlight else "warnings_heeded"
            self.counts[key] += 1
            self._event(t, TaskEvent.suggestion_followed if c is Cue.target_highlight else TaskEvent.warning_heeded,
                        cue=c.value, part=suggested)

    # -- coordination, decisions ------------------------------------------------------------------------------
    def _velocity_w(self) -> np.ndarray:
        return self.world.robot_velocity

    def _coordinate(self, t: float) -> None:
        placed_events = tuple(self._placed_events)
        self._placed_events.clear()
        tool = self.tool_w()
        st = self.coordinator.update(t, tool, self._velocity_w(), self.object_poses(tool),
                                     self.grasped if self.world_def.task_name != "insertion" else self.world_def.task.active_peg,
                                     placed_events)
        dist = self.nudge.distribute(t, "engaged", self.job.spec.task)
        if dist.assist != self.assist:
            if dist.assist.workspace_scale != self.assist.workspace_scale:
                m = reanchor_matrix(self.model, self.assist.workspace_scale, dist.assist.workspace_scale)
                self.world.x = m @ self.world.x
                self.participant.reanchor(m)
            self.assist = dist.assist
        self.participant.perceive_parameters(self.assist)
        shown = frozenset(dist.cues)
        indicators = self.mode.indicator_cues
        noticed = self.participant.see_cues(t, shown, indicators)
        if noticed:
            self._react_to_cues(t, noticed)
        rec = self.logs.recommender
        if shown != self.shown:
            rec.cues(t, shown, noticed=sorted(c.value for c in noticed))
            self.shown = shown
        if st.target != self._last_target:
            rec.target(t, st.target, intent=st.intent, entropy=st.intent_entropy, admissible=st.intent_admissible,
                       hard_warning=st.hard_warning, soft_suggestion=st.soft_suggestion, target_pose=st.target_pose)
            rec.sequence(t, st.sequence, planner_next=st.planner_next)
            self._last_target = st.target
        self._state = st

    def _theta_dynamics(self) -> np.ndarray:
        st = self._state
        target = self.world_def.to_model(st.target_tool) if st is not None and st.target_tool is not None else self.participant.goal()
        return self.model.theta(self.assist, target)

    def _snapshot(self, t: float) -> Any:
        x = self.world.x
        lay = self.model.layout
        th = self.world.theta
        f = self.model.contact_force(x, th)
        lever = self.model.params.contact.lever_arm
        wrench = np.array([*f, -lever * f[1], lever * f[0], 0.0])
        ee = np.eye(4)
        ee[:3, :3] = np.diag([1.0, -1.0, -1.0])
        tool = self.tool_w()
        ee[:3, 3] = tool + [0.0, 0.0, self.world_def.tool_offset]  # tcp_w()
        x_h = x[lay["handle_position"]]
        margin = 1.0 - float(np.linalg.norm(x_h)) / self.cfg.handle_radius
        return self.coordinator.snapshot(
            t, phase=self.participant.phase, ee_pose=ee, ee_twist=np.concatenate([x[lay["robot_velocity"]], np.zeros(3)]),
            handle_position=x_h, handle_twist=np.concatenate([x[lay["handle_velocity"]], np.zeros(3)]),
            handle_wrench=np.concatenate([self.participant.last_u, np.zeros(3)]), handle_margin=margin,
            contact_wrench=wrench, object_poses=self.object_poses(tool), active=tuple(self.nudge.active), assist=self.assist,
            global_state="engaged")

    def _decide(self, t: float, done: bool = False) -> None:
        snap = self._snapshot(t)
        if self.last_decision is not None:
            self.nudge.observe(Outcome(self.last_decision_t, self.last_decision, snap, tuple(self.events),
                                       trial_done=done, success=(self.success_at is not None) if done else None))
            self.events = []
        if done:
            return
        if self.mode.uses_recommender:
            self.logs.recommender.input(t, snap)
        nudge = self.nudge.decide(snap)
        if nudge is not None:
            self.counts["decisions"] += 1
            self.last_decision, self.last_decision_t = nudge, t

    # -- logs ---------------------------------------------------------------------------------------------------
    def _log_rows(self, t: float) -> None:
        x, th = self.world.x, self.world.theta
        lay = self.model.layout
        f = self.model.contact_force(x, th)
        lever = self.model.params.contact.lever_arm
        nan7 = [math.nan] * 7
        v_r = x[lay["robot_velocity"]]
        ref = self.world_def.to_world(self.model.robot_command(x, th)) + [0.0, 0.0, self.world_def.tool_offset]
        arm = [5, 5, *nan7, *nan7, *nan7, *nan7, *self.tcp_w(), *_TOP_DOWN_QUAT, *v_r, 0.0, 0.0, 0.0,
               *f, -lever * f[1], lever * f[0], 0.0, *ref, *_TOP_DOWN_QUAT, math.nan, 1 if self.grasped else 0]
        self.logs.arm.write_values(t, arm)
        rendered = self.model.rendered_force(x, th)
        nan6 = [math.nan] * 6
        hap = [5, 5, *x[lay["handle_position"]], 1.0, 0.0, 0.0, 0.0, *x[lay["handle_velocity"]], 0.0, 0.0, 0.0,
               *rendered, 0.0, 0.0, 0.0, *nan6, *nan6, *nan6, *nan6, math.nan, 0, *self.assist.as_vector()]
        self.logs.haptic.write_values(t, hap)

    def _log_operator(self, t: float) -> None:
        p = self.participant
        u = p.last_u
        self.logs.recommender.operator_input(
            t, human_force=[float(u[0]), float(u[1]), float(u[2])], max_force=float(p.follower.params.max_force),
            belief_std=self._belief_std(), phase=p.phase, part=p.part,
            noticed=sorted(c.value for c in p.noticed), perceived_assist=p.perceived.as_vector().tolist())

    def _belief_std(self) -> float:
        """The participant's believed robot-position std [m] (the batched engine overrides it)."""
        return self.participant.belief_std

    # -- the loop ------------------------------------------------------------------------------------------------
    def _start_mark(self) -> None:
        spec, job = self.job.spec, self.job
        meta = dict(
            trial_id=spec.trial_id, participant=spec.participant, task=spec.task, mode=spec.mode,
            recommender=job.recommender if self.mode.uses_recommender else "none", arm=job.arm or job.recommender,
            fidelity="model", index=spec.index, task_trial=spec.task_trial, repetition=spec.repetition, peg=spec.peg,
            time_limit=spec.time_limit, training=spec.training, seed=spec.seed,
            sensor_rate_hz=1.0 / (self.dt * self.cfg.sensor_log_decimation), mismatch=job.traits.mismatch,
            traits=job.traits.as_dict(), fixed_parameters=self.fixed.as_vector(),
        )
        if spec.task in ("gearbox", "training"):
            meta["planner"] = self.world_def.planner_inputs()
        self.logs.recommender.trial(0.0, "start", **meta)

    def run(self) -> dict[str, Any]:
        wall0 = _time.perf_counter()
        spec = self.job.spec
        self._start_mark()
        if self.world_def.task_name == "insertion":
            mouth_m = self.world_def.to_model(self.world_def.mouth_w())
            self.participant.start(mouth_m, self.world_def.task.active_peg, "task")
        else:
            self._next_part(0.0)
        limit_steps = int(math.floor(spec.time_limit / self.dt + 1e-9))
        hold = self.cfg.success_hold
        end_reason = "timeout"
        k = 0
        dec = self.cfg.sensor_log_decimation
        try:
            while k <= limit_steps:
                t = k * self.dt
                # decide before distributing at the same tick: a nudge lasting one decision
                # period is then replaced without a gap (with the opposite order the base set
                # would be in force for one distribution period at every decision)
                if k % self.div_decide == 0 and k > 0:
                    self._decide(t)
                if k % self.div_coord == 0:
                    self._coordinate(t)
                if k == 0:
                    self._decide(t)
                if k % dec == 0:
                    self._log_rows(t)
                if k % self.div_oplog == 0:
                    self._log_operator(t)
                if self.success_at is not None and t >= self.success_at + hold - 1e-9:
                    end_reason = "success"
                    break
                if k == limit_steps:
                    break
                self.world.set_theta(self._theta_dynamics())
                goal = self.participant.goal()
                theta_obs = self.model.theta(self.assist, goal)
                phi_world = ObservationModel.phi(tuple((self.shown | self.mode.indicator_cues) & _INFO))
                y = self.obs_world.sample(self.rng_perception, self.world.x, theta_obs, phi_world)
                u = self.participant.act(t, y)
                x = self.world.step(u)
                if not np.all(np.isfinite(x)):
                    raise ParameterError(f"trial {spec.trial_id}: the model state became non-finite at t = {t:.3f} s")
                k += 1
                self._now = k * self.dt
                self._task_step(self._now)
            t_end = k * self.dt
            success = self.success_at is not None
            if not success:
                self._event(t_end, TaskEvent.timeout)
                self.logs.recommender.success(t_end, False, task=spec.task, reason="timeout")
            self._decide(t_end, done=True)
            wall = _time.perf_counter() - wall0
            summary = {
                "trial_id": spec.trial_id, "key": self.job.key, "participant": spec.participant, "task": spec.task,
                "mode": spec.mode, "recommender": self.job.recommender, "arm": self.job.arm or self.job.recommender,
                "fidelity": "model", "index": spec.index, "seed": spec.seed, "success": success,
                "completion_time": (self.success_at if success else min(t_end, spec.time_limit)),
                "end_reason": end_reason, "simulated_time": t_end, "wall_time": wall,
                "parts_placed": len(self.placed), "fallbacks": self.nudge.fallbacks, "clamps": self.nudge.clamps,
                **self.counts,
            }
            self.logs.recommender.trial(t_end, "end", success=success, end_reason=end_reason,
                                        completion_time=summary["completion_time"])
        finally:
            self.logs.close()
        stable = {k: v for k, v in summary.items() if k != "wall_time"}  # the logs do not depend on the machine
        (Path(self.job.out) / "summary.json").write_text(json.dumps(stable, sort_keys=True, indent=1) + "\n")
        return summary
