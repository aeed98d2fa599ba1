"""Building recommenders by name — for ``teleonudge plant run`` and for the studies.

The plant never imports the recommender rooms (ARCHITECTURE.md: plant hosts any object that
satisfies :class:`~teleonudge.models.vocabulary.Recommender`); ``studies`` may use every room,
so the mapping from a name to a recommender object lives here.

=======================  ==================================================================
name                     recommender
=======================  ==================================================================
``none``                 no recommender (only modes without recommender channels)
``heuristic``            the hand-crafted deterministic policy (bandit/, thesis 4.3.3)
``bandit``               the dynamic + informational linear-TS bandits (bandit/, 4.3)
``stackelberg_discrete`` the receding-horizon Stackelberg leader (leader/, eqs. 4.13-4.14);
                         ``stackelberg`` is the same
``stackelberg_bilevel``  the continuous bilevel leader (leader/, eq. 4.2)
=======================  ==================================================================

In a study every trial builds its own recommender from the trial's seed (initialised from the
configured prior for the bandit), so trials are independent and any executor gives the same
result. The Stackelberg leaders reason through the *leader's follower model* — the model-matched
participant's internal model, gains and perception, carried by :class:`RecommenderContext` —
whatever the simulated participant really is: that mismatch is what ``teleonudge compare``
sweeps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from teleonudge.models.config import ConfigError, ParameterError

__all__ = ["RECOMMENDERS", "STUDY_RECOMMENDERS", "RecommenderSettings", "RecommenderContext", "context_from_runtime",
           "make_recommender"]

#: Every accepted name (``stackelberg`` is ``stackelberg_discrete``).
RECOMMENDERS: tuple[str, ...] = ("none", "bandit", "heuristic", "stackelberg", "stackelberg_discrete", "stackelberg_bilevel")
#: The names a study lists.
STUDY_RECOMMENDERS: tuple[str, ...] = ("none", "heuristic", "bandit", "stackelberg_discrete", "stackelberg_bilevel")


@dataclasses.dataclass(frozen=True)
class RecommenderSettings:
    """Where the recommenders' configurations come from."""

    bandit_config: str = "bandit"  # BanditConfig source
    bandit_prior: str = ""  # prior file (``teleonudge bandit prior``); "" = uninformative start
    leader_config: str = ""  # leader config source ("" = the leader's packaged default)
    # keep the leaders' wall-clock timings (timing_ms, solve_ms) in the decision diagnostics;
    # off: the logs of a seeded trial are byte-identical across runs, executors and machines
    log_timing: bool = False

    def __post_init__(self) -> None:
        if self.bandit_prior and not Path(self.bandit_prior).is_file():
            raise ConfigError(f"bandit_prior file not found: {self.bandit_prior!r}")


@dataclasses.dataclass(frozen=True)
class RecommenderContext:
    """What a model-based leader needs to know of its follower model and the task."""

    task: str
    follower_params: Any = None  # TeleopParams of the leader's follower model
    observation_params: Any = None  # ObservationParams
    gains: Any = None  # GainSet for follower_params
    operator_params: Any = None  # OperatorParams of the leader's follower model
    decision_period: float = 0.5  # [s]
    base_position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # p_WB of the model frame in {W} [m]
    tool_offset: float = 0.0  # TCP height above the model's tool point [m] (snapshots carry the TCP)
    target_offset: float = 0.0  # model target above the snapshot's target TCP pose [m]


def context_from_runtime(follower_model: dict[str, Any], task: str) -> RecommenderContext:
    """The leader's context from a plant runtime's ``LockstepRuntime.follower_model()`` dict
    (the trial's follower operator's internal model and frames)."""
    fm = follower_model
    return RecommenderContext(task=task, follower_params=fm["params"], observation_params=fm["observation_params"],
                              gains=fm["gains"], operator_params=fm["operator_params"],
                              decision_period=fm["decision_period"], base_position=tuple(fm["base_position"]),
                              tool_offset=fm["tool_offset"], target_offset=fm["target_offset"])


#: Diagnostics keys of the leaders that hold wall-clock durations [ms].
WALL_CLOCK_KEYS: frozenset[str] = frozenset({"timing_ms", "solve_ms"})


def _without_wall_clock(value: Any) -> Any:
    """``value`` (nested mappings and lists) without the :data:`WALL_CLOCK_KEYS` entries."""
    if isinstance(value, Mapping):
        return {k: _without_wall_clock(v) for k, v in value.items() if k not in WALL_CLOCK_KEYS}
    if isinstance(value, (list, tuple)):
        return type(value)(_without_wall_clock(v) for v in value)
    return value


class ModelFrameLeader:
    """A Stackelberg leader fed snapshots in the model's tool-point convention: snapshots carry
    the TCP (``ee_position``) and the coordinator's target TCP pose, the model moves a tool point
    (the peg tip in the insertion task) towards a phase target (the hole mouth); the adapter
    shifts both along z of {W} before the leader maps {W} to its model frame."""

    def __init__(self, leader: Any, tool_offset: float, target_offset: float, log_timing: bool = False) -> None:
        self.leader = leader
        self.tool_offset = float(tool_offset)
        self.target_offset = float(target_offset)
        self.log_timing = bool(log_timing)
        self.source = getattr(leader, "source", "stackelberg")

    def decide(self, snapshot: Any) -> Any:
        ee = np.asarray(snapshot.ee_position, dtype=float) - [0.0, 0.0, self.tool_offset]
        tp = snapshot.target_pose
        if tp is not None:
            tp = np.array(tp, dtype=float)
            tp[2] += self.target_offset
        nudge = self.leader.decide(dataclasses.replace(snapshot, ee_position=ee, target_pose=tp))
        if self.log_timing:
            return nudge
        return dataclasses.replace(nudge, diagnostics=_without_wall_clock(nudge.diagnostics))

    def observe(self, outcome: Any) -> None:
        self.leader.observe(outcome)


def make_recommender(name: str, rng: np.random.Generator, *, prior: str | None = None,
                     context: RecommenderContext | None = None, settings: RecommenderSettings | None = None,
                     base: Any = None) -> Any:
    """The recommender called ``name`` (None for "none"), seeded by ``rng``. ``prior`` (or
    ``settings.bandit_prior``) initialises the bandit; ``context`` tells a Stackelberg leader its
    follower model (required for the leaders: a leader without one is refused); ``base``
    (an AssistParams) is the parameter set the recommender falls back to (default: assist.toml
    [base]) — it should be the trial's fixed set, so that a fallback does not flip parameters."""
    if name not in RECOMMENDERS:
        raise ParameterError(f"recommender = {name!r} is not one of {list(RECOMMENDERS)}")
    settings = settings or RecommenderSettings()
    if name == "none":
        return None
    if name in ("bandit", "heuristic"):
        from teleonudge.bandit.config import BanditConfig
        from teleonudge.bandit.recommender import BanditRecommender, HeuristicPolicy

        from .cache import config as cached

        config = cached(BanditConfig.load, settings.bandit_config)
        if name == "heuristic":
            return HeuristicPolicy(config, rng, base=base)
        return BanditRecommender(config, rng, base=base, prior=prior or settings.bandit_prior or None)
    if context is None or context.gains is None:
        raise ConfigError(f"recommender {name!r}: the Stackelberg leader reasons through a follower model; pass a "
                          "RecommenderContext with the follower's params and gains (plant: LockstepRuntime.follower_model())")
    return _build_leader(name, context, settings, base)


def _build_leader(name: str, context: RecommenderContext, settings: RecommenderSettings, base: Any) -> Any:
    """The leader room's StackelbergLeader (or BilevelLeader) on the context's follower model,
    with the snapshot frame of the trial (``[leader.snapshot]`` base position)."""
    from teleonudge.leader.config import LeaderConfig
    from teleonudge.leader.stackelberg import StackelbergLeader

    cfg = LeaderConfig.from_config(settings.leader_config) if settings.leader_config else LeaderConfig.default()
    cfg = dataclasses.replace(cfg, snapshot=dataclasses.replace(cfg.snapshot, base_position=tuple(context.base_position)))
    leader = StackelbergLeader(context.follower_params, context.gains, cfg, operator=context.operator_params,
                               observation=context.observation_params, base=base)
    if name == "stackelberg_bilevel":
        from teleonudge.leader.bilevel import BilevelLeader

        leader = BilevelLeader(leader)
    return ModelFrameLeader(leader, context.tool_offset, context.target_offset, settings.log_timing)
