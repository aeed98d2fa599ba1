"""Recommender factory for the plant runtime: ``none``, ``bandit``, ``stackelberg``.

The plant never imports the recommender rooms (ARCHITECTURE.md: plant hosts any object that
satisfies :class:`~teleonudge.models.vocabulary.Recommender`); ``studies`` may use every
room, so the mapping from a name on the command line to a recommender object lives here and
``teleonudge plant run`` calls it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from teleonudge.models.config import ConfigError, ParameterError

__all__ = ["RECOMMENDERS", "make_recommender"]

RECOMMENDERS: tuple[str, ...] = ("none", "bandit", "heuristic", "stackelberg")


def make_recommender(name: str, rng: np.random.Generator, *, prior: str | None = None) -> Any:
    """The recommender called ``name`` (None for "none"), seeded by ``rng``."""
    if name not in RECOMMENDERS:
        raise ParameterError(f"recommender = {name!r} is not one of {list(RECOMMENDERS)}")
    if name == "none":
        return None
    if name in ("bandit", "heuristic"):
        from teleonudge.bandit.config import BanditConfig
        from teleonudge.bandit.recommender import BanditRecommender, HeuristicPolicy

        config = BanditConfig.load()
        if name == "heuristic":
            return HeuristicPolicy(config, rng)
        return BanditRecommender(config, rng, prior=prior)
    try:
        from teleonudge.leader import recommender as leader_recommender  # type: ignore[attr-defined]
    except ImportError as exc:
        raise ConfigError(
            "recommender 'stackelberg' is not available yet: teleonudge.leader has no recommender module "
            f"(the Stackelberg leader of issue 5 is still being written): {exc}"
        ) from exc
    factory = getattr(leader_recommender, "make_recommender", None)
    if factory is None:
        raise ConfigError("teleonudge.leader.recommender has no make_recommender(rng) factory")
    return factory(rng=rng)
