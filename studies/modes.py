"""The six feedback modes of thesis 5.2 as frozen configurations of the channels.

A :class:`FeedbackMode` says which channels a trial has: haptic rendering of the coupling and of
contact forces, audio, the standard indicators that are always shown, whether the operator may
set parameters by hand, and which recommender channels (informational, dynamic, the insertion
helper) are active. Parameters that no recommender adapts are the fixed base set of
``configs/assist.toml`` (or, with manual adjustment, the participant's own choice).

:class:`ModeGate` makes any recommender (bandit, Stackelberg discrete or bilevel, heuristic, or
none) run *in* a mode: it is itself a :class:`~teleonudge.models.vocabulary.Recommender` that
forwards to the hosted one only when the mode has a recommender channel and removes what the
mode does not allow (cues when the informational channel is off, parameter changes when the
dynamic channel is off, audio-only cues without audio), then sets the insertion helper by
phase. What it removed is listed in the nudge's diagnostics, and the hosted recommender is
told the nudge *as applied* in :meth:`ModeGate.observe`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from teleonudge.models.config import ConfigError, ParameterError, build, load_toml, require_range
from teleonudge.models.params import TeleopParams
from teleonudge.models.vocabulary import (
    ASSIST_FIELDS,
    AssistParams,
    Cue,
    CueCatalogue,
    Modality,
    Nudge,
    Outcome,
    Recommender,
    TaskSnapshot,
)

__all__ = [
    "MODE_NAMES",
    "FeedbackMode",
    "HelperConfig",
    "RenderingConfig",
    "ModeSet",
    "load_modes",
    "mode_teleop_params",
    "ModeGate",
]

#: The thesis's six modes, in its order (5.2).
MODE_NAMES: tuple[str, ...] = ("manual", "base", "enhanced_base", "pure_info", "pure_dynamics", "full")


@dataclasses.dataclass(frozen=True)
class FeedbackMode:
    """One feedback mode (thesis 5.2): which channels are present."""

    name: str
    label: str
    coupling_rendering: bool  # teleoperation coupling force rendered at the handle
    contact_rendering: bool  # contact force rendered at the handle
    audio: bool  # audio signals / audio-modality cues available
    indicators: tuple[str, ...] = ()  # cues always shown as continuous read-outs
    manual_adjustment: bool = False  # operator may set parameters at the start of a trial
    info_channel: bool = False  # recommender's informational channel active
    dynamic_channel: bool = False  # recommender's dynamic channel active
    insertion_helper: bool = False  # haptic insertion helper on

    def __post_init__(self) -> None:
        allowed = [c.value for c in Cue]
        bad = [c for c in self.indicators if c not in allowed]
        if bad:
            raise ParameterError(f"mode {self.name!r}: indicators {bad} are not cues; allowed: {allowed}")
        if self.contact_rendering and not self.coupling_rendering:
            raise ParameterError(f"mode {self.name!r}: contact_rendering needs coupling_rendering (one haptic device)")
        if self.insertion_helper and not self.contact_rendering:
            raise ParameterError(f"mode {self.name!r}: insertion_helper renders contact forces; needs contact_rendering")

    @property
    def uses_recommender(self) -> bool:
        """True if a hosted recommender is consulted in this mode."""
        return self.info_channel or self.dynamic_channel

    @functools.cached_property
    def indicator_cues(self) -> frozenset[Cue]:
        return frozenset(Cue(c) for c in self.indicators)


@dataclasses.dataclass(frozen=True)
class HelperConfig:
    """The insertion helper when a mode has it on."""

    gain: float = 1.0  # insertion_helper_gain [-]
    phases: tuple[str, ...] = ("align", "insert")

    def __post_init__(self) -> None:
        require_range("helper.gain", self.gain, 0.0, math.inf)
        if not self.phases:
            raise ParameterError("helper.phases must list at least one phase")


@dataclasses.dataclass(frozen=True)
class RenderingConfig:
    """How strongly contact forces are rendered at the handle when a mode renders them."""

    contact_gain: float = 0.2  # TeleopParams contact.feedback_gain [-]
    insertion_gain: float = 0.2  # TeleopParams contact.insertion_gain [-]

    def __post_init__(self) -> None:
        require_range("rendering.contact_gain", self.contact_gain, 0.0, 1.0, lo_open=True)
        require_range("rendering.insertion_gain", self.insertion_gain, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class ModeSet:
    """All modes with their order and the helper settings."""

    modes: Mapping[str, FeedbackMode]
    order: tuple[str, ...]
    helper: HelperConfig = HelperConfig()
    rendering: RenderingConfig = RenderingConfig()

    def __post_init__(self) -> None:
        missing = [n for n in self.order if n not in self.modes]
        if missing:
            raise ConfigError(f"modes: order names unknown mode(s) {missing}; modes: {sorted(self.modes)}")
        if len(set(self.order)) != len(self.order):
            raise ConfigError(f"modes: order has duplicates {list(self.order)}")

    def __getitem__(self, name: str) -> FeedbackMode:
        try:
            return self.modes[name]
        except KeyError:
            raise ParameterError(f"unknown feedback mode {name!r}; modes: {list(self.order)}") from None

    def __iter__(self):
        return (self.modes[n] for n in self.order)

    @property
    def names(self) -> tuple[str, ...]:
        return self.order

    def labels(self) -> dict[str, str]:
        return {n: self.modes[n].label for n in self.order}


def _load_modes(source: str | Path) -> ModeSet:
    data = load_toml(source)
    extra = sorted(set(data) - {"order", "helper", "modes", "rendering"})
    if extra:
        raise ConfigError(f"{source}: unknown key(s) {extra}; allowed: ['helper', 'modes', 'order', 'rendering']")
    table = data.get("modes", {})
    if not isinstance(table, Mapping) or not table:
        raise ConfigError(f"{source}: [modes] must define at least one mode")
    modes = {}
    for name, body in table.items():
        if not isinstance(body, Mapping):
            raise ConfigError(f"{source} [modes.{name}]: expected a table")
        modes[name] = build(FeedbackMode, {"name": name, **body}, f"{source} [modes.{name}]")
    helper = build(HelperConfig, data.get("helper", {}), f"{source} [helper]")
    rendering = build(RenderingConfig, data.get("rendering", {}), f"{source} [rendering]")
    order = tuple(data.get("order", list(modes)))
    return ModeSet(modes=modes, order=order, helper=helper, rendering=rendering)


@functools.cache
def _default_modes() -> ModeSet:
    return _load_modes("studies/modes")


def load_modes(source: str | Path | None = None) -> ModeSet:
    """The feedback modes of ``configs/studies/modes.toml`` (or a path)."""
    return _default_modes() if source is None else _load_modes(source)


@functools.lru_cache(maxsize=256)  # frozen records in and out: every trial of a condition shares one
def mode_teleop_params(mode: FeedbackMode, params: TeleopParams, rendering: RenderingConfig = RenderingConfig()) -> TeleopParams:
    """The teleoperation model of a trial in ``mode``: without coupling rendering the handle
    feels no coupling spring (k_c = 0, and no coupling damping); with contact rendering the
    contact force is rendered with ``rendering.contact_gain`` and the insertion helper with
    ``rendering.insertion_gain``; without it neither is rendered (both gains 0)."""
    out = dataclasses.replace(params, contact=dataclasses.replace(
        params.contact, feedback_gain=rendering.contact_gain, insertion_gain=rendering.insertion_gain))
    if not mode.coupling_rendering:
        out = dataclasses.replace(
            out,
            coupling=dataclasses.replace(out.coupling, stiffness=0.0, damping_ratio=0.0,
                                         angular_stiffness=0.0, angular_damping_ratio=0.0),
        )
    if not mode.contact_rendering:
        out = dataclasses.replace(out, contact=dataclasses.replace(out.contact, feedback_gain=0.0, insertion_gain=0.0))
    return out


class ModeGate:
    """Host a recommender inside a feedback mode (see the module docstring).

    ``inner`` may be ``None`` (no recommender: only the fixed parameters are issued); ``fixed``
    are the parameters in force when the dynamic channel is off (the base set, or the
    participant's manual choice); ``decision_period`` [s] is the duration of issued nudges."""

    def __init__(
        self,
        mode: FeedbackMode,
        inner: Recommender | None,
        fixed: AssistParams,
        helper: HelperConfig = HelperConfig(),
        catalogue: CueCatalogue | None = None,
        decision_period: float = 0.5,
    ) -> None:
        if mode.uses_recommender and inner is None:
            raise ParameterError(f"mode {mode.name!r} needs a recommender (its channels are active)")
        if inner is not None and not isinstance(inner, Recommender):
            raise ParameterError(f"recommender {type(inner).__name__} does not satisfy the Recommender protocol")
        self.mode = mode
        self.inner = inner if mode.uses_recommender else None
        self.fixed = fixed
        self.helper = helper
        self.catalogue = catalogue or CueCatalogue.default()
        self.decision_period = float(decision_period)
        self.source = f"mode:{mode.name}"
        #: the cues this mode lets through (fixed by the mode and the catalogue)
        self._allowed_cues = frozenset(c for c in Cue if self._allowed_cue(c))

    def helper_gain(self, task: str, phase: str) -> float:
        """The insertion-helper gain the mode sets for a task phase."""
        if self.mode.insertion_helper and task == "insertion" and phase in self.helper.phases:
            return self.helper.gain
        return 0.0

    def _allowed_cue(self, cue: Cue) -> bool:
        if not self.mode.info_channel:
            return False
        mods = self.catalogue[cue].modalities
        return self.mode.audio or Modality.visual in mods

    def decide(self, snapshot: TaskSnapshot) -> Nudge:
        t = float(snapshot.t)
        gain = self.helper_gain(snapshot.task, snapshot.phase)
        if self.inner is None:
            assist = self.fixed.replace(insertion_helper_gain=gain)
            return Nudge(assist=assist, cues=frozenset(), start_time=t, duration=self.decision_period,
                         source=self.source, diagnostics={"mode": self.mode.name})
        inner = self.inner.decide(snapshot)
        removed: dict[str, Any] = {}
        cues = inner.cues & self._allowed_cues
        if cues != inner.cues:
            removed["cues"] = sorted(c.value for c in inner.cues - cues)
        if self.mode.dynamic_channel and inner.assist is not None:
            assist = inner.assist
        elif self.mode.dynamic_channel:
            assist = snapshot.assist if snapshot.assist is not None else self.fixed
        else:
            assist = self.fixed
            if inner.assist is not None and inner.assist != self.fixed:
                removed["assist"] = {n: getattr(inner.assist, n) for n in ASSIST_FIELDS}
        assist = assist.replace(insertion_helper_gain=gain)
        diag = {"mode": self.mode.name, "inner_source": inner.source, "inner": dict(inner.diagnostics)}
        if removed:
            diag["removed_by_mode"] = removed
        return Nudge(assist=assist, cues=cues, start_time=t, duration=inner.duration or self.decision_period,
                     source=inner.source or self.source, diagnostics=diag)

    def observe(self, outcome: Outcome) -> None:
        if self.inner is not None:
            self.inner.observe(outcome)
